"""Each recipe trial counts once: the first committed episode of a trial is the trial's, later
ones (a trial run again after its lease expired, by a cell that came back) are duplicates, kept
in the store and never trained on or scored twice."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, TypeVar

R = TypeVar("R")


def split_duplicates(rows: Iterable[R]) -> tuple[list[R], list[R]]:
    """(rows without the duplicates, the duplicates) of index rows in commit order: a row whose
    ``trial`` an earlier row already has is a duplicate; rows without a trial are all kept."""
    seen: set[str] = set()
    kept: list[R] = []
    dups: list[R] = []
    for row in rows:
        trial = getattr(row, "trial", "")
        if trial and trial in seen:
            dups.append(row)
            continue
        if trial:
            seen.add(trial)
        kept.append(row)
    return kept, dups


def first_per_trial(rows: Iterable[R]) -> list[R]:
    """``rows`` (in commit order) without the duplicates of :func:`split_duplicates`."""
    return split_duplicates(rows)[0]


def trial_order_key(row: Any) -> tuple[int, int]:
    """Rollouts by their initial state's seed (a fleet's leased trials and a local run's cells
    alike: which cell finished first must not change which ones come first), rows without a
    seed afterwards in commit order (stable sort)."""
    seed = getattr(row, "seed", None)
    return (0, int(seed)) if seed is not None else (1, 0)
