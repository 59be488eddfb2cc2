"""Per-cell quotas of the store's ingest (issue 39): one cell (the cell of the ingest key, which
the router binds to the sender's identity) fills only its own share of the pending table and
sends at most ``max_ingest_rate_per_cell`` chunks a second. A refusal is
``StoreError("busy")`` naming the limit. Not thread-safe: the ingestor calls it under its lock.
"""

from __future__ import annotations

from dataclasses import dataclass

from replay_store.config import StoreConfig
from replay_store.errors import StoreError

MAX_RATE_CELLS = 4096
"""Most cells whose request rate the store tracks at once (more are answered ``busy``)."""


class _Bucket:
    """A token bucket: ``rate`` tokens a second up to ``burst``."""

    def __init__(self, rate: float, burst: float, now_s: float):
        self.rate, self.burst, self.tokens, self.t = rate, burst, burst, now_s

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now_s - self.t) * self.rate)
        self.t = now_s
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True

    def idle(self, now_s: float) -> bool:
        """Full again (nothing to remember)."""
        return self.tokens + (now_s - self.t) * self.rate >= self.burst


@dataclass
class _Use:
    episodes: int = 0
    nbytes: int = 0


class CellQuotas:
    """Each cell's pending episodes and bytes, and its request rate."""

    def __init__(self, cfg: StoreConfig):
        self.cfg = cfg
        self._use: dict[str, _Use] = {}
        """Only cells with something pending."""
        self._rates: dict[str, _Bucket] = {}

    def check(self, cell: str, new_episode: bool, nbytes: int) -> None:
        """Room in ``cell``'s share for ``nbytes`` more (and one more episode if new)."""
        cfg, use = self.cfg, self._use.get(cell, _Use())
        if new_episode and use.episodes >= cfg.max_pending_episodes_per_cell:
            raise StoreError(
                "busy",
                f"cell {cell}: {use.episodes} episodes pending "
                f"(store.max_pending_episodes_per_cell={cfg.max_pending_episodes_per_cell}); "
                "retry later",
            )
        if use.nbytes + nbytes > cfg.max_pending_bytes_per_cell:
            raise StoreError(
                "busy",
                f"cell {cell}: {use.nbytes} bytes pending "
                f"(store.max_pending_bytes_per_cell={cfg.max_pending_bytes_per_cell}); "
                "retry later",
            )

    def add(self, cell: str, episodes: int, nbytes: int) -> None:
        use = self._use.setdefault(cell, _Use())
        use.episodes += episodes
        use.nbytes += nbytes

    def forget(self, cell: str, nbytes: int) -> None:
        """One pending episode of ``cell`` holding ``nbytes`` left the table."""
        use = self._use.get(cell)
        if use is not None:
            use.episodes -= 1
            use.nbytes -= nbytes
            if use.episodes <= 0:
                del self._use[cell]

    def admit(self, cell: str, now_s: float) -> None:
        """The cell's request rate (``store.max_ingest_rate_per_cell`` chunks a second, bursts of
        twice that): over it, ``busy`` naming the limit, before any work on the chunk."""
        rate = self.cfg.max_ingest_rate_per_cell
        bucket = self._rates.get(cell)
        if bucket is None:
            if len(self._rates) >= MAX_RATE_CELLS:  # bounded: forget the idle ones first
                self.expire(now_s)
            if len(self._rates) >= MAX_RATE_CELLS:
                raise StoreError("busy", f"{len(self._rates)} cells sending at once; retry later")
            bucket = self._rates[cell] = _Bucket(rate, 2 * rate, now_s)
        if not bucket.take(now_s):
            raise StoreError(
                "busy",
                f"cell {cell}: over store.max_ingest_rate_per_cell={rate:g} chunks/s; retry later",
            )

    def expire(self, now_s: float) -> None:
        """Forget the rates of cells that have been quiet long enough to be full again."""
        for cell in [c for c, b in self._rates.items() if b.idle(now_s)]:
            del self._rates[cell]
