"""Policy models and the checkpoint format (safetensors + JSON sidecar), shared by actors and
the learner. Scripted demonstrators live in :mod:`actors.demonstrators`.

* :mod:`policies.diffusion` — Diffusion Policy (Chi et al.), CNN variant, low-dim and image;
* :mod:`policies.checkpoint` — save / load / verify checkpoints, spec checks against a cell;
* :mod:`policies.runtime` — the actor-side ``autoil.core.Policy`` adapter of a checkpoint.
"""
