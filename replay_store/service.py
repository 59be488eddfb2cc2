"""``autoil store``: the replay store service.

Serves, on the bus of ``--fleet``:

- ``store/ingest/*/*`` (``EpisodeChunk`` -> ``IngestAck``; see :mod:`replay_store.ingest`),
- ``store/episodes/list`` (``EpisodeQuery`` -> ``EpisodeList``) and ``store/episodes/read``
  (``BlobRead(name=episode_id)`` -> ``BlobChunk`` of the MCAP file),
- ``store/checkpoints/put|get|list`` (``BlobPut`` -> ``Ok``; ``BlobRead`` -> ``BlobChunk``;
  anything -> ``Ok`` with a JSON list); with ``store.checkpoint_public_key`` a ``put`` is taken
  only under the learner's signature (required on an authenticated fleet),
- records every ``Tag`` on ``tags/*`` (``tags.jsonl``, then the index), and announces
  ``EpisodeCommitted`` on ``store/committed/{id}`` after the commit ack.

One store per root: the service holds the root's lock (``store.lock``, an ``flock`` the kernel
releases when the process dies); a second store on the same root exits with an error naming the
holder (pid, host). ``main`` takes the lock before it joins the bus.

Bad input anywhere is answered with an ``ErrorReply`` / ``IngestAck(rejected)`` and counted
(``Bus.errors_by_code``); the store keeps serving. Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from dataclasses import replace
from pathlib import Path

from bus import config as cfglib
from bus.errors import BusError, ConfigError
from bus.flags import add_bus_flags, resolve
from bus.messages import (
    BlobPut,
    BlobRead,
    EpisodeChunk,
    EpisodeCommitted,
    EpisodeList,
    EpisodeQuery,
    Tag,
)
from bus.runner import Exit, run_command, serve
from bus.session import Bus
from bus.signing import Verifier, require_signing
from replay_store.blobs import Blobs
from replay_store.config import Layout, StoreConfig
from replay_store.durable import DurableDirs, StoreLock, StoreLocked
from replay_store.index import Index, to_episode_row
from replay_store.ingest import Ingestor
from replay_store.rebuild import TagLog, startup_scan
from telemetry.publisher import TelemetryPublisher
from telemetry.services import StoreTelemetry

log = logging.getLogger("autoil.store")

SHUTDOWN_GRACE_S = 30.0
"""After SIGTERM/SIGINT the store ends within this long, also when its shutdown is stuck
(``bus.flags.stop_on_signals``: every thread's stack goes to its log). Ending it loses nothing:
an episode is durable before it is acknowledged, and actors resend what was not (the kill
tests SIGKILL it mid-ingest). Seen once: a grid cell's store still up 70 s after its conductor
died (test_run.py's grid test, run 82), with nothing in its log to say where."""


class StoreService:
    """The store's bus endpoints over one root: ``start()``, then ``run(stop)`` (main thread)."""

    def __init__(self, cfg: StoreConfig, bus: Bus, lock: StoreLock | None = None):
        """Takes the root's lock (or ``lock``, already held; StoreLocked when another holds it)."""
        self.cfg = cfg
        self.bus = bus
        self.layout = Layout(Path(cfg.root))
        self.lock = lock or StoreLock(self.layout.root)
        try:
            require_signing(
                bus.authenticated,
                bool(cfg.checkpoint_public_key),
                cfg.allow_unsigned_uploads,
                "the store needs "
                "store.checkpoint_public_key (the learner's checkpoint-signing.pub)",
                "store.allow_unsigned_uploads",
                log,
                "any session allowed to query store/checkpoints/put can store checkpoints",
            )
            verifier = (
                Verifier.from_file(cfg.checkpoint_public_key) if cfg.checkpoint_public_key else None
            )
            self.dirs = DurableDirs(self.layout.root)
            self.layout.make_dirs(self.dirs)
            self.index = Index(self.layout.index_path)
        except BaseException:
            self.lock.release()
            raise
        self.tag_log = TagLog(self.layout.tags_log)
        self._announcements: queue.SimpleQueue[EpisodeCommitted] = queue.SimpleQueue()
        bound = bus.authenticated if cfg.cell_bound_ids == "auto" else cfg.cell_bound_ids
        self.ingestor = Ingestor(
            cfg,
            bus.keys,
            self.index,
            self._announcements.put,
            bus.count_error,
            self.dirs,
            cell_bound=bound,
            encoders=cfg.ingest_workers,
        )
        self.blobs = Blobs(cfg, self.index, self.dirs, verifier, bus.cfg.fleet)
        self.tags_recorded = 0
        self.telemetry = StoreTelemetry(TelemetryPublisher(bus, cfg.node_id), self.layout.root)

    def start(self) -> None:
        """Recover the root (quarantine ``.partial``, index stray files), then declare endpoints."""
        report = startup_scan(self.layout, self.index)
        if report.quarantined or report.episodes or report.problems:
            log.warning(
                "start-up: quarantined %s; indexed %d stray file(s); problems: %s",
                report.quarantined,
                report.episodes,
                report.problems,
            )
        if report.unreadable:
            log.error(
                "start-up: %d file(s) could not be read and were left in place, not "
                "indexed (the next start retries): %s",
                len(report.unreadable),
                report.unreadable,
            )
        k, b = self.bus.keys, self.bus
        b.queryable(
            k.ingest_all(),
            EpisodeChunk,
            self.ingestor.handle,
            complete=False,
            workers=self.cfg.ingest_workers,
        )
        b.queryable(k.store_episodes("list"), EpisodeQuery, self._list)
        b.queryable(k.store_episodes("read"), BlobRead, lambda _k, r: self.blobs.read_episode(r))
        # the one endpoint here that changes state from a single query: its exact key only
        b.queryable(
            k.store_checkpoints("put"),
            BlobPut,
            lambda _k, r: self.blobs.put_checkpoint(r),
            exact=True,
        )
        b.queryable(
            k.store_checkpoints("get"), BlobRead, lambda _k, r: self.blobs.read_checkpoint(r)
        )
        b.queryable(k.store_checkpoints("list"), None, lambda _k, _r: self.blobs.list_checkpoints())
        b.subscribe(k.tags_all(), Tag, self._on_tag)

    def _list(self, _key: str, q: EpisodeQuery) -> EpisodeList:
        rows, total = self.index.query(q)
        return EpisodeList(rows=tuple(to_episode_row(r) for r in rows), total=total)

    def _on_tag(self, key: str, tag: Tag) -> None:
        """Record a tag (also for episodes not committed yet: commit and tag events race)."""
        if key != self.bus.keys.tag(tag.episode_id):
            self.bus.count_error("key_mismatch", key, f"tag for {tag.episode_id} on another key")
            return
        row = self.index.episode(tag.episode_id)
        if row is not None and tag.cell not in ("unknown", row["cell"]):  # (may precede it)
            self.bus.count_error(
                "cell_mismatch",
                key,
                f"tag of {tag.episode_id} names cell {tag.cell!r}; the episode is "
                f"{row['cell']!r}'s",
            )
            return
        received_ns = time.time_ns()
        self.tag_log.append(tag, received_ns)
        self.index.add_tag(tag, received_ns)
        self.tags_recorded += 1

    def run(self, stop: threading.Event) -> None:
        """Main loop until ``stop``: announce commits, expire idle pending state, tick heartbeat."""
        period_s = min(0.25, self.bus.cfg.heartbeat_interval_s / 2)

        def step() -> dict[str, str]:
            try:
                msg = self._announcements.get(timeout=period_s)
                self.bus.put(self.bus.keys.committed(msg.meta.episode_id), msg)
                self.telemetry.committed(msg.size_bytes)
            except queue.Empty:
                self.ingestor.expire()
                self.blobs.expire(self.cfg.pending_ttl_s)
            stats = self.ingestor.stats()
            self.telemetry.tick(stats, self.tags_recorded)
            return {**{k: str(v) for k, v in stats.items()}, "tags": str(self.tags_recorded)}

        serve(self.bus, stop, step, on_stop=(self.telemetry.close,))

    def close(self) -> None:
        """Stop the encoder threads, close the index, then release the root's lock."""
        try:
            self.ingestor.close()
            self.index.close()
        finally:
            self.lock.release()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil store", description=__doc__.split("\n\n")[0])
    p.add_argument("--root", help="store directory (overrides [store] root)")
    p.add_argument("--id", help="node id (overrides [store] node_id)")
    add_bus_flags(p)
    return p


def load_config(args: argparse.Namespace) -> tuple[StoreConfig, object]:
    resolved = resolve(args)
    cfg = cfglib.load(StoreConfig, resolved.data, "store")
    changes = {k: v for k, v in (("root", args.root), ("node_id", args.id)) if v}
    try:
        return replace(cfg, **changes), resolved.bus
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(
        "store",
        args.verbose,
        lambda stop: _serve(args, stop),
        exits=(Exit((BusError, ConfigError, StoreLocked)),),
        shutdown_grace_s=SHUTDOWN_GRACE_S,
    )


def _serve(args: argparse.Namespace, stop: threading.Event) -> None:
    cfg, bus_cfg = load_config(args)
    lock = StoreLock(Path(cfg.root))  # before the bus: a refused store never joins it
    with lock, Bus(bus_cfg, "store", cfg.node_id) as bus:
        service = StoreService(cfg, bus, lock)
        resolved = {"store": cfglib.to_plain(cfg), "bus": cfglib.to_plain(bus_cfg)}
        (Path(cfg.root) / "store_config.json").write_text(json.dumps(resolved, indent=1))
        try:
            service.start()
            print(f"autoil store {cfg.node_id} serving {cfg.root}", flush=True)
            service.run(stop)
        finally:
            bus.close()  # no handler runs past this point
            service.close()
