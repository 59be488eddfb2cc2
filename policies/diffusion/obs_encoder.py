"""Observation encoders: per-step observation dict -> one feature vector per step.

``ObsEncoder`` concatenates, in a fixed order, the low-dim keys as they are (already normalised
by the policy) and one :class:`ImageEncoder` feature per camera key. Shapes:
{key: (N, *shape)} -> (N, Do), Do = sum of low-dim sizes + feature_dim * n_cameras.
Camera images arrive as uint8 (N,H,W,3) upright and are mapped to float (N,3,H,W) in [-1, 1].
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from policies.diffusion.vision import ImageEncoder


def image_to_float(images: torch.Tensor) -> torch.Tensor:
    """(N,H,W,3) uint8 -> (N,3,H,W) float32 in [-1, 1] (the reference's image range normaliser)."""
    return images.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0


class ObsEncoder(nn.Module):
    """Low-dim keys concatenated + one ResNet-18/spatial-softmax feature per camera key."""

    def __init__(
        self,
        lowdim_shapes: Mapping[str, tuple[int, ...]],
        image_keys: tuple[str, ...] = (),
        crop_hw: tuple[int, int] = (76, 76),
        num_kp: int = 32,
        feature_dim: int = 64,
    ):
        super().__init__()
        self.lowdim_keys = tuple(lowdim_shapes)
        self.lowdim_dim = sum(math.prod(s) for s in lowdim_shapes.values())
        self.image_keys = tuple(image_keys)
        self.cameras = nn.ModuleDict(
            {k: ImageEncoder(crop_hw, num_kp, feature_dim) for k in self.image_keys}
        )
        self.output_dim = self.lowdim_dim + feature_dim * len(self.image_keys)

    def forward(
        self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        n = next(iter(obs.values())).shape[0]
        parts = [obs[k].reshape(n, -1).float() for k in self.lowdim_keys]
        parts += [self.cameras[k](image_to_float(obs[k]), generator) for k in self.image_keys]
        return torch.cat(parts, dim=-1)
