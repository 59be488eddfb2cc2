"""Chunks that arrive for an episode id that is already committed: a re-send, or a conflict?

Committed episodes are immutable. A chunk for a committed id is compared with the committed file:

- its steps must equal a contiguous window of the committed steps (found by its first ``t_ns``;
  the final chunk's window must end at the last step), with the same obs keys and dtypes;
- the final chunk's metadata and initial state must equal the committed ones.

A chunk that matches is a re-send (an actor whose ack was lost); one that does not is a
*conflict*: a different episode under a used id, which the store refuses (it is never written,
and never acknowledged ``committed``, so the actor keeps it). Chunkings may differ between the
two sends. The committed episodes being compared are decoded once and kept (a few, bounded by
bytes) while their chunks arrive.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from bus import codec
from bus.messages import EpisodeChunk, StepBlock
from episodes.format import Episode, EpisodeFileError, read_episode
from replay_store.errors import StoreError


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def _arrays(s: StepBlock) -> dict[str, np.ndarray | None]:
    return {
        "t_ns": s.t_ns,
        "actions": s.actions,
        "states": s.states,
        "rewards": s.rewards,
        **{f"obs/{k}": v for k, v in s.obs.items()},
    }


def window_differs(stored: StepBlock, block: StepBlock, *, final: bool) -> str:
    """Why ``block`` is not a window of ``stored`` ("" when it is; the last one when ``final``)."""
    want, have = _arrays(stored), _arrays(block)
    if sorted(want) != sorted(have) or any((want[k] is None) != (have[k] is None) for k in want):
        return f"arrays {sorted(k for k in have if have[k] is not None)} differ from the committed"
    n, m = stored.n_steps, block.n_steps
    if m > n:
        return f"{m} steps, the committed episode has {n}"
    if final:
        offsets = [n - m]
    elif m == 0:
        offsets = [0]
    else:
        offsets = [int(i) for i in np.flatnonzero(stored.t_ns[: n - m + 1] == block.t_ns[0])]
    for off in offsets:
        if all(want[k] is None or _same(want[k][off : off + m], have[k]) for k in want):
            return ""
    return "its steps are not the committed episode's"


class ResendCheck:
    """Compares chunks with committed episodes; thread-safe. ``keep_bytes`` bounds the cache."""

    def __init__(self, root: Path, keep_bytes: int):
        self.root = Path(root)
        self.keep_bytes = keep_bytes
        self._cache: OrderedDict[tuple[str, str], tuple[Episode, int]] = OrderedDict()
        self._lock = threading.Lock()

    def differs(self, chunk: EpisodeChunk, row: dict) -> str:
        """Why ``chunk`` conflicts with the committed episode of index ``row`` ("" if it does not).

        Reads the committed file (once per episode while cached); StoreError("io") when it cannot.
        """
        ep = self._episode(row)
        if chunk.final:
            if chunk.meta != ep.meta:
                return "its metadata differs from the committed episode's"
            if (chunk.initial_state is None) != (ep.initial_state is None) or (
                chunk.initial_state is not None
                and codec.encode(chunk.initial_state) != codec.encode(ep.initial_state)
            ):
                return "its initial state differs from the committed episode's"
        return window_differs(ep.steps, chunk.steps, final=chunk.final)

    def forget(self, episode_id: str) -> None:
        """Drop a cached episode (after its final chunk was checked)."""
        with self._lock:
            for key in [k for k in self._cache if k[0] == episode_id]:
                del self._cache[key]

    def _cached_bytes(self) -> int:
        return sum(n for _, n in self._cache.values())

    def _episode(self, row: dict) -> Episode:
        key = (row["episode_id"], row["sha256"])
        with self._lock:  # one reader per committed episode; chunks of others wait (rare path)
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit[0]
            try:
                ep = read_episode(self.root / row["path"])
            except EpisodeFileError as exc:
                raise StoreError(
                    "io",
                    f"cannot read committed {row['episode_id']} to compare "
                    f"a re-send with it: {exc}",
                ) from exc
            size = sum(a.nbytes for a in _arrays(ep.steps).values() if a is not None)
            self._cache[key] = (ep, size)
            while len(self._cache) > 1 and self._cached_bytes() > self.keep_bytes:
                self._cache.popitem(last=False)
            return ep
