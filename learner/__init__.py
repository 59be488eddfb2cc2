"""The learner: builds the human/autonomous training mixture from the store, trains (Diffusion
Policy first; ACT and IDQL later), evaluates, and publishes checkpoints that actors hot-swap.

Not yet implemented: issue 5 delivers it.
"""
