"""Diffusion Policy (Chi et al. 2023), CNN variant: ConditionalUnet1D over action sequences,
conditioned on low-dim and/or image observation features, trained with DDPM (epsilon
prediction) and sampled with DDPM or DDIM. See :mod:`policies.diffusion.policy`."""

from policies.diffusion.policy import ALGORITHM, DiffusionConfig, DiffusionPolicy

__all__ = ["ALGORITHM", "DiffusionConfig", "DiffusionPolicy"]
