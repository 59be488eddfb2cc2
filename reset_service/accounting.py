"""Per-cell reset accounting: time, failure rate, operator interventions and seconds.

Kept by the reset service, rewritten atomically to a JSON file on every change (the recipe reads
it), and published as ``Metrics`` (``reset/{cell}/...`` names). Not thread-safe: the service's
main loop owns it.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class CellAccount:
    plans: int = 0
    """Plans sent (every attempt, operator checks included)."""
    resets: int = 0
    """Resets completed (verified)."""
    failures: int = 0
    """Plans that failed (primitive, verification or timeout)."""
    timeouts: int = 0
    retries: int = 0
    operator_requests: int = 0
    operator_resolutions: int = 0
    operator_s: float = 0.0
    reset_s: float = 0.0
    """Sum over completed resets of trigger -> verified ready, seconds."""
    episodes: int = 0
    violations: int = 0
    turnaround_s: list[float] = field(default_factory=list)
    """Per completed reset after a tag: tag -> ready, seconds (bounded to the last 10,000)."""


class Accounting:
    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self.cells: dict[str, CellAccount] = {}
        self.dirty = False

    def cell(self, cell: str) -> CellAccount:
        self.dirty = True
        return self.cells.setdefault(cell, CellAccount())

    def completed(self, cell: str, seconds: float, after_tag: bool) -> None:
        acc = self.cell(cell)
        acc.resets += 1
        acc.reset_s += seconds
        if after_tag:
            acc.turnaround_s = (acc.turnaround_s + [seconds])[-10_000:]

    def snapshot(self) -> dict:
        """JSON-ready: per cell counters, failure rate, turnaround p50/p99, and fleet totals."""
        cells = {}
        for name, acc in sorted(self.cells.items()):
            d = asdict(acc)
            d["failure_rate"] = acc.failures / acc.plans if acc.plans else 0.0
            d["turnaround_p50_s"], d["turnaround_p99_s"] = _pcts(acc.turnaround_s)
            cells[name] = d
        allt = [t for acc in self.cells.values() for t in acc.turnaround_s]
        keys = (
            "plans",
            "resets",
            "failures",
            "timeouts",
            "retries",
            "operator_requests",
            "operator_resolutions",
            "operator_s",
            "reset_s",
            "episodes",
            "violations",
        )
        total = {k: sum(getattr(a, k) for a in self.cells.values()) for k in keys}
        total["failure_rate"] = total["failures"] / total["plans"] if total["plans"] else 0.0
        total["turnaround_p50_s"], total["turnaround_p99_s"] = _pcts(allt)
        return {"cells": cells, "total": total}

    def flat_metrics(self) -> dict[str, float]:
        """``reset/{cell}/{name}`` scalars for a ``Metrics`` message."""
        out: dict[str, float] = {}
        for cell, d in self.snapshot()["cells"].items():
            for k, v in d.items():
                if isinstance(v, int | float) and np.isfinite(v):
                    out[f"reset/{cell}/{k}"] = float(v)
        return out

    def write(self) -> None:
        """Rewrite the JSON file atomically (tmp + fsync + rename) when anything changed."""
        if self.path is None or not self.dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w") as f:
            json.dump(self.snapshot(), f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self.dirty = False


def _pcts(values: list[float]) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))
