"""Linear normaliser ``normalize(x) = x * scale + offset``, one rule per key (``MODES``):

- ``limits`` (the default): per dimension, data min..max -> [-1, 1]; a dimension whose range is
  below ``range_eps`` is shifted to 0 instead of scaled (as the reference does);
- ``max_abs``: the reference's low-dim observation rule: no offset and one scale, 1 / max |x|,
  shared by every key with this mode (the reference normalises the concatenated obs vector);
- ``identity``: scale 1, offset 0: quaternions, and delta actions already in [-1, 1] (fitting
  ``identity`` to data outside [-1, 1] is an error: the sampler clips to that range).

Statistics are tensors so that a checkpoint carries them in its safetensors file; a key without
statistics is an error, never passed through. The mode only decides how they are fitted.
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


MODES = ("limits", "max_abs", "identity")


def fit_fixed(data: np.ndarray, scale: float) -> dict[str, torch.Tensor]:
    """Statistics with one scale for every dimension and no offset (``max_abs``, ``identity``)."""
    x = torch.as_tensor(np.asarray(data), dtype=torch.float32)
    lo, hi = x.min(dim=0).values, x.max(dim=0).values
    return {
        "scale": torch.full_like(lo, scale),
        "offset": torch.zeros_like(lo),
        "min": lo,
        "max": hi,
    }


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

    def fit(self, data: Mapping[str, np.ndarray], modes: Mapping[str, str] | None = None) -> None:
        """Fit every key of ``data`` by its mode in ``modes`` (default ``limits``)."""
        modes = dict(modes or {})
        unknown = {k: m for k, m in modes.items() if m not in MODES}
        if unknown:
            raise ValueError(f"normalisation modes must be one of {MODES}, got {unknown}")
        shared = [np.asarray(data[k]) for k in data if modes.get(k) == "max_abs"]
        peak = max((float(np.abs(x).max()) for x in shared if x.size), default=0.0)
        for key, value in data.items():
            mode = modes.get(key, "limits")
            if mode == "limits":
                self.set_stats(key, fit_limits(value))
            elif mode == "max_abs":
                self.set_stats(key, fit_fixed(value, 1.0 / peak if peak > 0 else 1.0))
            else:
                outside = float(np.abs(np.asarray(value)).max(initial=0.0))
                if outside > 1.0 + 1e-6:
                    raise ValueError(
                        f"normalisation identity for {key!r}: its data reach "
                        f"{outside:.3g}, outside [-1, 1] (use limits or max_abs)"
                    )
                self.set_stats(key, fit_fixed(value, 1.0))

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
        return {
            f"{k}__{n}": t.detach().cpu().contiguous()
            for k in self.keys
            for n, t in self.stats(k).items()
        }

    def load_tensors(self, tensors: Mapping[str, torch.Tensor], keys: list[str]) -> None:
        """Install ``keys``' statistics from ``state_tensors`` output; MissingStats if absent."""
        for key in keys:
            missing = [n for n in self.STATS if f"{key}__{n}" not in tensors]
            if missing:
                raise MissingStats(f"checkpoint lacks normaliser statistics {key}__{missing[0]}")
            self.set_stats(key, {n: tensors[f"{key}__{n}"] for n in self.STATS})
