"""Per-dimension linear normaliser, Diffusion Policy's "limits" mode: data min..max -> [-1, 1].

``normalize(x) = x * scale + offset``; a dimension whose range is below ``range_eps`` is shifted
to 0 instead of scaled (as the reference does). Statistics are tensors so that a checkpoint
carries them in its safetensors file; a key without statistics is an error, never passed through.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn


class MissingStats(KeyError):
    """The normaliser has no statistics for a key it was asked to transform."""


def fit_limits(data: np.ndarray, range_eps: float = 1e-4) -> dict[str, torch.Tensor]:
    """Statistics of ``data`` (N, *shape) over its first axis: scale, offset, min, max, each
    float32 of ``shape`` (so they broadcast over leading batch/time axes)."""
    x = torch.as_tensor(np.asarray(data), dtype=torch.float32)
    lo, hi = x.min(dim=0).values, x.max(dim=0).values
    span = hi - lo
    flat = span < range_eps
    scale = torch.where(flat, torch.ones_like(span), 2.0 / torch.where(flat, 1.0, span))
    offset = torch.where(flat, -lo, -1.0 - scale * lo)
    return {"scale": scale, "offset": offset, "min": lo, "max": hi}


class LinearNormalizer(nn.Module):
    """key -> per-dimension scale/offset of that key's per-step shape; use on (..., *shape)."""

    STATS = ("scale", "offset", "min", "max")

    def __init__(self) -> None:
        super().__init__()
        self.keys: list[str] = []

    def set_stats(self, key: str, stats: Mapping[str, torch.Tensor]) -> None:
        """Install statistics for ``key`` (as buffers, so they follow ``.to(device)``)."""
        for name in self.STATS:
            self.register_buffer(f"{key}__{name}", torch.as_tensor(stats[name]).float().clone())
        if key not in self.keys:
            self.keys.append(key)

    def fit(self, data: Mapping[str, np.ndarray]) -> None:
        for key, value in data.items():
            self.set_stats(key, fit_limits(value))

    def stats(self, key: str) -> dict[str, torch.Tensor]:
        if key not in self.keys:
            raise MissingStats(f"normaliser has no statistics for {key!r} (has {self.keys})")
        return {name: getattr(self, f"{key}__{name}") for name in self.STATS}

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """x (..., *shape of key) -> normalised, same shape (statistics broadcast)."""
        s = self.stats(key)
        return x * s["scale"] + s["offset"]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        s = self.stats(key)
        return (x - s["offset"]) / s["scale"]

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Flat name -> tensor (``<key>__<stat>``) for a checkpoint."""
        return {f"{k}__{n}": t.detach().cpu().contiguous() for k in self.keys
                for n, t in self.stats(k).items()}  # fmt: skip

    def load_tensors(self, tensors: Mapping[str, torch.Tensor], keys: list[str]) -> None:
        """Install ``keys``' statistics from ``state_tensors`` output; MissingStats if absent."""
        for key in keys:
            missing = [n for n in self.STATS if f"{key}__{n}" not in tensors]
            if missing:
                raise MissingStats(f"checkpoint lacks normaliser statistics {key}__{missing[0]}")
            self.set_stats(key, {n: tensors[f"{key}__{n}"] for n in self.STATS})
