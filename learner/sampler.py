"""Which windows go into each batch: per-source mixture weights, plain aggregation, and a
per-sample weight hook (e.g. novelty weights from an ensemble), all from one seeded generator.

``aggregate``: window i is drawn with probability proportional to w_i (w = 1 without a hook).
``weighted``: a source s is drawn with probability weights[s] (normalised over the sources
with weight > 0), then a window of s proportionally to w_i. A source with weight > 0 but no
windows is an error, never a quiet renormalisation over the others. Draws are with replacement,
batch by batch.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

SampleWeight = Callable[[np.ndarray], np.ndarray]
"""window ids (N,) -> non-negative weights (N,)."""


class MixtureSampler:
    """Seeded batches of window indices; see the module docstring for the modes."""

    def __init__(
        self,
        window_source: np.ndarray,
        *,
        weights: Mapping[str, float] | None = None,
        sample_weight: SampleWeight | None = None,
        seed: int = 0,
    ):
        window_source = np.asarray(window_source)
        n = len(window_source)
        if n == 0:
            raise ValueError("no windows to sample from")
        w = np.ones(n) if sample_weight is None else np.asarray(sample_weight(np.arange(n)), float)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(
                "sample_weight must return (N,) finite non-negative weights, not all 0"
            )
        self.rng = np.random.default_rng(seed)
        self._groups: list[tuple[np.ndarray, np.ndarray]] = []
        if not weights:
            self._source_p = np.ones(1)
            self._groups.append((np.arange(n), w / w.sum()))
            return
        have = set(window_source.tolist())
        empty = [s for s, p in weights.items() if p > 0 and s not in have]
        if empty:
            raise ValueError(
                f"weighted mixture: source {empty[0]!r} (weight "
                f"{weights[empty[0]]:g}) has no windows (sources with windows: "
                f"{sorted(have)})"
            )
        present = {s: float(p) for s, p in weights.items() if p > 0}
        if not present:
            raise ValueError(f"weighted mixture: every weight of {sorted(weights)} is 0")
        other = sorted(set(window_source.tolist()) - set(weights))
        if other:
            raise ValueError(f"windows of source {other[0]!r} have no mixture weight")
        for s in present:
            ids = np.flatnonzero(window_source == s)
            if w[ids].sum() <= 0:
                raise ValueError(f"every window of source {s!r} has weight 0")
            self._groups.append((ids, w[ids] / w[ids].sum()))
        p = np.array(list(present.values()))
        self._source_p = p / p.sum()
        self.sources = tuple(present)

    def sample(self, batch_size: int) -> np.ndarray:
        """(batch_size,) window indices."""
        which = self.rng.choice(len(self._groups), size=batch_size, p=self._source_p)
        out = np.empty(batch_size, dtype=np.int64)
        for g, (ids, p) in enumerate(self._groups):
            mask = which == g
            if mask.any():
                out[mask] = self.rng.choice(ids, size=int(mask.sum()), p=p)
        return out

    def state(self) -> dict:
        """The generator state (JSON-able), for resuming."""
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state
