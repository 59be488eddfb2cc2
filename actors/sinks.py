"""Where an actor's chunks go: a local directory of MCAP files, or the store through a spool.

``StoreDelivery`` bundles what streaming to the store needs in one process: the bus session
(liveliness token ``alive/actor/{cell}``), the durable spool, the deliverer thread and the chunk
pipe that feeds the spool off the control loop.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from actors.delivery import Deliverer
from actors.recorder import ChunkPipe
from actors.spool import Spool, SpoolFull, SpoolLocked
from bus.config import BusConfig
from bus.errors import BusError, ConfigError
from bus.keys import check_id
from bus.messages import EpisodeChunk, StepBlock
from bus.runner import Exit
from bus.session import Bus
from episodes.format import Episode, concat_blocks, write_episode

log = logging.getLogger("autoil.actor")


def default_spool_dir(cell: str) -> Path:
    """``$AUTOIL_SPOOL_DIR/<cell>``, else ``$XDG_STATE_HOME/autoil/spool/<cell>``
    (``~/.local/state`` by default): it must outlive the process, so not a temp dir."""
    check_id(cell, "cell")
    if os.environ.get("AUTOIL_SPOOL_DIR"):
        return Path(os.environ["AUTOIL_SPOOL_DIR"]) / cell
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "autoil" / "spool" / cell


MAX_SLOTS = 64
"""Most default worker slots ``<prefix>-<k>`` tried on one host."""


def claim_slot(prefix: str, max_bytes: int, max_slots: int = MAX_SLOTS) -> tuple[str, Spool]:
    """The first free worker slot on this host: cell id ``<prefix>-<k>`` (k = 0, 1, ...) with
    its default spool (:func:`default_spool_dir`) opened and locked; (cell, spool).

    "Free" means its spool lock can be taken, so N workers started the same way each get a slot
    of their own, and a restarted worker takes back the lowest free one and delivers what that
    spool still holds. SpoolLocked when all ``max_slots`` are held. Does not block.
    """
    for k in range(max_slots):
        cell = check_id(f"{prefix}-{k}", "cell")
        try:
            return cell, Spool(default_spool_dir(cell), max_bytes=max_bytes)
        except SpoolLocked:
            continue
    root = default_spool_dir(f"{prefix}-0").parent
    raise SpoolLocked(
        root,
        f"all {max_slots} worker slots {prefix}-0..{max_slots - 1} (spools "
        f"in {root}) are held by running workers",
    )


def conflict_message(exc: SpoolLocked) -> str:
    """A SpoolLocked error with the fix, for a command's stderr."""
    return (
        f"{exc}: another worker holds it; pass --cell NAME (a cell id of its own, with its "
        "own spool) or --spool DIR, or stop that worker"
    )


EXITS = (
    Exit(SpoolFull, 4, lambda e: f"collection stopped: {e}"),  # everything spooled so far is kept
    Exit(SpoolLocked, 2, conflict_message),
    Exit((BusError, ConfigError, ValueError, KeyError, RuntimeError, OSError)),
)
"""How ``autoil actor`` and ``autoil demo`` end on an error (``bus.runner.run_command``): a full
spool exits 4, everything else 2, each with one line on stderr."""


class DirectorySink:
    """Writes each finished episode as ``DIR/<episode_id>.mcap`` (atomic; no bus involved)."""

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._blocks: dict[str, dict[int, StepBlock]] = {}
        self.written: list[Path] = []

    def put(self, chunk: EpisodeChunk) -> None:
        blocks = self._blocks.setdefault(chunk.episode_id, {})
        blocks[chunk.seq] = chunk.steps
        if not chunk.final:
            return
        assert chunk.meta is not None  # guaranteed by EpisodeChunk's validation
        steps = concat_blocks([blocks[s] for s in sorted(blocks)])
        path = self.out_dir / f"{chunk.episode_id}.mcap"
        write_episode(
            path, Episode(meta=chunk.meta, steps=steps, initial_state=chunk.initial_state)
        )
        del self._blocks[chunk.episode_id]
        self.written.append(path)


class SpoolSink:
    """Spools each chunk durably and wakes the deliverer when an episode is sealed."""

    def __init__(self, spool: Spool, deliverer: Deliverer):
        self.spool, self.deliverer = spool, deliverer

    def put(self, chunk: EpisodeChunk) -> None:
        self.spool.append(chunk)  # raises SpoolFull: kept by the pipe, raised to the loop
        if chunk.final:
            self.deliverer.wake()


class StoreDelivery:
    """Bus session + spool + deliverer + pipe for one cell. Use as a context manager."""

    def __init__(
        self,
        bus_cfg: BusConfig,
        cell: str,
        spool: Spool | Path,
        spool_max_bytes: int,
        *,
        role: str = "actor",
        bus: Bus | None = None,
    ):
        """``spool``: an open Spool (this object then owns it: see :func:`claim_slot`) or the
        directory of one; SpoolLocked (before any bus session opens) when another holds it."""
        self.spool = spool if isinstance(spool, Spool) else Spool(Path(spool), spool_max_bytes)
        spool_dir = self.spool.root
        self._own_bus = bus is None
        try:
            self.bus = bus or Bus(bus_cfg, role, cell)
        except BaseException:
            self.spool.close()
            raise
        self.deliverer = Deliverer(self.bus, self.spool)
        self.deliverer.start()
        self.pipe = ChunkPipe(SpoolSink(self.spool, self.deliverer))
        backlog = len(self.spool.pending())
        if backlog:
            log.info("resuming delivery of %d spooled episodes from %s", backlog, spool_dir)

    def wait_delivered(self, timeout_s: float, report_every_s: float = 5.0) -> bool:
        """Wait until the store acknowledged every spooled episode; prints progress to stderr."""
        self.pipe.flush()
        deadline = time.monotonic() + timeout_s
        while True:
            if self.deliverer.wait_idle(min(report_every_s, max(0.0, deadline - time.monotonic()))):
                return True
            stats: dict[str, Any] = self.deliverer.stats()
            if time.monotonic() >= deadline:
                print(
                    f"{stats['backlog_episodes']} episodes not yet acknowledged; they stay in "
                    f"{self.spool.root} and are sent on the next run with the same --spool",
                    file=sys.stderr,
                    flush=True,
                )
                return False
            print(
                f"waiting for the store: {stats['backlog_episodes']} episodes spooled "
                f"(last error: {stats.get('last_error') or 'none'})",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        try:
            self.pipe.close()
        finally:
            self.deliverer.stop()
            self.spool.close()
            if self._own_bus:
                self.bus.close()

    def __enter__(self) -> StoreDelivery:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
