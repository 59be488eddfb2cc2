"""Policy models and the checkpoint format (safetensors + JSON sidecar), shared by actors and
the learner. Scripted demonstrators live in :mod:`actors.demonstrators`.

* :mod:`policies.diffusion` — Diffusion Policy (Chi et al.), CNN variant, low-dim and image;
* :mod:`policies.act` — ACT (Zhao et al.); :mod:`policies.idql` — IDQL (a Diffusion Policy actor
  whose proposals an IQL critic ranks); :mod:`policies.algorithms` — the classes by name;
* :mod:`policies.checkpoint` — save / load / verify checkpoints, spec checks against a cell;
* :mod:`policies.runtime` — the actor-side ``autoil.core.Policy`` adapter of a checkpoint.
"""
