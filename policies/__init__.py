"""Policy models and the checkpoint format (safetensors + JSON sidecar), shared by actors and
the learner. Scripted demonstrators live in :mod:`actors.demonstrators`.

Not yet implemented: issue 5 delivers Diffusion Policy here.
"""
