"""IDQL (Implicit Diffusion Q-Learning): a Diffusion Policy actor whose K proposals an IQL critic
ranks; :mod:`policies.idql.policy` (config, policy, design) and :mod:`policies.idql.critic`."""
