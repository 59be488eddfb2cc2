"""``autoil success``: tags every committed episode with its task's detector.

Listens on ``store/committed/*`` (``EpisodeCommitted``); a short handler puts a job on a bounded
queue; one worker thread fetches the episode from the store (``store/episodes/read``), runs the
detector and publishes a ``Tag`` on ``tags/{episode_id}``, feeding the stationarity monitor,
whose alarm changes go out as ``StationarityAlarm`` on ``success/alarms/{id}``. The main loop
ticks the heartbeat, publishes rolling rates as ``Telemetry`` on ``telemetry/{id}/success_rates``
and runs catch-up passes (the store's untagged episodes) at start, after a queue overflow, until
one is answered, and every ``reconcile_every_s``: a tag is put without an acknowledgement, so
one sent while no store was up is sent again (the tags this process made are kept, bounded, and
re-published, never re-detected or counted twice by the stationarity monitor).
``success/status/{id}`` answers a ``SuccessStatus``. Holds ``alive/success/{id}``.

Catch-up passes page the store's listing with its keyset cursor (``EpisodeQuery.after_*``): the
untagged set shrinks as the pass tags it, and an offset would skip episodes. An episode that
could not be read (``success.tagger.TagDeferred``, after the tagger's own bounded retries) gets
no tag and stays untagged: the passes try it again with a doubling backoff
(:mod:`success.retries`). Episodes the tagger cannot judge get an ``error`` tag and the service
keeps running; each pass also re-detects the store's ``error``-tagged episodes, at most
``error_retries`` times each. Runs until SIGINT/SIGTERM.
Subcommands: ``autoil success train|audit|status`` (see ``autoil success COMMAND --help``).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import OrderedDict
from typing import Any, Literal

from bus import config as cfglib
from bus.errors import BusError, ConfigError
from bus.flags import add_bus_flags, resolve
from bus.messages import (
    EpisodeCommitted,
    EpisodeList,
    EpisodeQuery,
    SuccessStatus,
    Tag,
    Telemetry,
)
from bus.runner import run_command, serve
from bus.session import Bus
from episodes.store_client import after
from success.config import SuccessConfig
from success.detectors import make_detectors
from success.retries import RetryBook
from success.stationarity import StationarityMonitor
from success.tagger import Job, TagDeferred, Tagger
from telemetry.publisher import TelemetryPublisher
from telemetry.services import SuccessTelemetry

SHUTDOWN_GRACE_S = 30.0
"""After SIGTERM/SIGINT the service ends within this long, also when its shutdown is stuck
(``bus.flags.stop_on_signals``): it holds no data that a later stop would still deliver."""

RECENT_TAGS = 8192
"""Tags this process made that it keeps to re-publish (oldest dropped first)."""

log = logging.getLogger("autoil.success")


class SuccessService:
    """``start()`` declares endpoints and starts the worker; ``run(stop)`` is the main loop."""

    def __init__(self, cfg: SuccessConfig, bus: Bus, detectors: dict[str, Any]):
        self.cfg, self.bus = cfg, bus
        self._stop = threading.Event()
        self.tagger = Tagger(cfg, bus, detectors, self._stop)
        self.retries = RetryBook(cfg.fetch_backoff_s, cfg.retry_max_backoff_s, cfg.error_retries)
        self.deferrals = self.redetected = 0
        """Jobs that ended without a tag (a failed read); error tags replaced on re-detection."""
        self.monitor = StationarityMonitor(cfg.stationarity)
        self.jobs: queue.Queue[Job] = queue.Queue(maxsize=cfg.queue_size)
        self.tagged = self.errors = self.overflows = 0
        self._need_backfill = threading.Event()
        self._next_reconcile = 0.0
        self._recent: OrderedDict[str, tuple[int, Tag]] = OrderedDict()  # id -> (commit ns, tag)
        self.republished = self.catchup_failures = 0
        self._worker = threading.Thread(target=self._work, name="success-worker", daemon=True)
        self._publish_alarm = bus.publisher(bus.keys.success_alarms(cfg.node_id))
        self._publish_rates = bus.publisher(
            bus.keys.telemetry(cfg.node_id, "success_rates"), best_effort=True
        )
        self.telemetry = SuccessTelemetry(TelemetryPublisher(bus, cfg.node_id))

    def start(self) -> None:
        k = self.bus.keys
        self.bus.subscribe(k.committed_all(), EpisodeCommitted, self._on_committed)
        self.bus.queryable(k.success_status(self.cfg.node_id), None, lambda *_: self.status())
        if self.cfg.backfill_on_start:
            self._need_backfill.set()
        self._worker.start()

    def _on_committed(self, key: str, msg: EpisodeCommitted) -> None:
        """Zenoh thread: enqueue, never block; a full queue is counted and caught up later."""
        if self.bus.keys.committed(msg.meta.episode_id) != key:
            self.bus.count_error("key_mismatch", key, f"commit of {msg.meta.episode_id}")
            return
        try:
            self.jobs.put_nowait(Job.of_commit(msg))
        except queue.Full:
            self.overflows += 1
            self._need_backfill.set()
            log.warning(
                "job queue full (%d): %s left for catch-up",
                self.cfg.queue_size,
                msg.meta.episode_id,
            )

    def process(self, job: Job, error_retry: bool = False) -> None:
        """Tag one job, publish the tag and any alarm changes (worker thread). A commit this
        process tagged already (the same episode and commit time: its commit event after a
        catch-up, or a tag the store never received) gets the same tag again. A job whose
        episode could not be read gets no tag and is deferred (:mod:`success.retries`).
        ``error_retry``: the store's newest tag of it is ``error``; detect again and publish
        only a tag that is not ``error`` (one more ``error`` is counted against the episode)."""
        if not self.tagger.wants(job):
            return
        eid, old = job.episode_id, self._recent.get(job.episode_id)
        if old is not None and old[0] == job.committed_unix_ns:
            if not (error_retry and old[1].label == "error"):
                self.bus.put(self.bus.keys.tag(eid), old[1])
                self.republished += 1
                return
        try:
            tag = self.tagger.tag(job)
        except TagDeferred as exc:  # its backoff counts from the last failed try
            failures, wait_s = self.retries.defer(eid, time.monotonic())
            self.deferrals += 1
            log.warning(
                "%s: no tag (%s); deferred %d time(s), tried again in %.1f s or later",
                eid,
                exc,
                failures,
                wait_s,
            )
            return
        self.retries.done(eid)
        if error_retry:
            if tag.label == "error":
                self.retries.error_again(eid, time.monotonic(), tag.reason)
                return
            self.retries.error_cleared(eid)
            self.redetected += 1
            log.info("%s: its error tag replaced by %s on re-detection", eid, tag.label)
        self._recent[eid] = (job.committed_unix_ns, tag)
        self._recent.move_to_end(eid)
        if len(self._recent) > RECENT_TAGS:
            self._recent.popitem(last=False)
        self.bus.put(self.bus.keys.tag(eid), tag)
        self.tagged += 1
        self.errors += tag.label == "error"
        self.telemetry.tag(tag)
        for alarm in self.monitor.observe(tag):
            log.warning(
                "stationarity alarm %s: %s %s %s %d/%d -> %d/%d (z=%.2f)",
                alarm.state,
                alarm.scope,
                alarm.scope_id,
                alarm.policy_version,
                alarm.baseline_successes,
                alarm.baseline_n,
                alarm.recent_successes,
                alarm.recent_n,
                alarm.z,
            )
            self._publish_alarm(alarm)
            self.telemetry.alarm(alarm)

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                job = self.jobs.get(timeout=0.2)
            except queue.Empty:
                now_s, retry_s = time.monotonic(), self.retries.next_due_s()
                due = self.cfg.reconcile_every_s and now_s >= self._next_reconcile
                if (
                    self._need_backfill.is_set()
                    or due
                    or (retry_s is not None and now_s >= retry_s)
                ):
                    self._need_backfill.clear()
                    if self.backfill() is None:  # no store answered: again on the next idle tick
                        self._need_backfill.set()
                    self._next_reconcile = time.monotonic() + self.cfg.reconcile_every_s
                continue
            self.process(job)

    def backfill(self) -> int | None:
        """One reconciliation: tag the store's untagged episodes (deferred ones when due), then
        re-detect its ``error``-tagged ones (bounded); how many were processed, None when no
        store answered."""
        done = self._pass("untagged")
        if done is None:
            return None
        again = self._pass("error")
        if done or again:
            log.info("catch-up: %d untagged and %d error-tagged episode(s) tried", done, again or 0)
        return done + (again or 0)

    def _pass(self, label: Literal["untagged", "error"]) -> int | None:
        """Page through the store's episodes whose newest tag is ``label`` (keyset cursor: the
        set shrinks as it is tagged) and process each that is due; None when no store
        answered."""
        q, done, seen = EpisodeQuery(label=label, limit=self.cfg.catchup_page_rows), 0, set()
        while not self._stop.is_set():
            try:
                page = self.bus.query(
                    self.bus.keys.store_episodes("list"), q, EpisodeList, self.cfg.fetch_timeout_s
                )
            except BusError as exc:
                self.catchup_failures += 1
                log.info("catch-up: no store answered (%s); trying again", exc)
                return None
            for row in page.rows:
                job, now_s = Job.of_row(row), time.monotonic()
                seen.add(row.episode_id)
                if self._stop.is_set() or not self.tagger.wants(job):
                    continue
                if label == "untagged" and not self.retries.deferred_due(job.episode_id, now_s):
                    continue
                if label == "error" and not self.retries.error_due(job.episode_id, now_s):
                    continue
                self.process(job, error_retry=label == "error")
                done += 1
            if not page.rows or q.offset + len(page.rows) >= page.total:
                if label == "untagged" and not self._stop.is_set():
                    self.retries.forget_deferred_except(seen)  # tagged elsewhere since
                break
            q = after(q, page.rows[-1])
        return done

    def status(self) -> SuccessStatus:
        return SuccessStatus(
            node_id=self.cfg.node_id,
            tagged=self.tagged,
            errors=self.errors,
            queue_depth=self.jobs.qsize(),
            overflows=self.overflows,
            rates=tuple(self.monitor.rates()),
            alarms=tuple(self.monitor.active_alarms()),
            t_unix_ns=time.time_ns(),
        )

    def rates_telemetry(self) -> Telemetry:
        scalars: dict[str, float] = {}
        for r in self.monitor.rates():
            base = f"{r.scope}/{r.scope_id}/{r.policy_version}"
            scalars[f"{base}/rate"], scalars[f"{base}/n"] = r.rate, float(r.n)
        return Telemetry(
            source=self.cfg.node_id,
            stream="success_rates",
            t_ns=time.monotonic_ns(),
            scalars=scalars,
            text=self.monitor.rule,
        )

    def run(self, stop: threading.Event) -> None:
        """Main loop until ``stop``: heartbeat, rate telemetry; then stops the worker."""
        period_s = min(0.25, self.bus.cfg.heartbeat_interval_s / 2)
        next_rates = time.monotonic() + period_s

        def step() -> dict[str, str]:
            nonlocal next_rates
            if time.monotonic() >= next_rates:
                self._publish_rates(self.rates_telemetry())
                next_rates = time.monotonic() + self.cfg.stationarity.publish_every_s
            return {
                "state": "ok" if self._worker.is_alive() else "worker_dead",
                "tagged": str(self.tagged),
                "errors": str(self.errors),
                "queue": str(self.jobs.qsize()),
                "overflows": str(self.overflows),
                "deferred": str(len(self.retries.deferred)),
            }

        serve(self.bus, stop, step, wait_s=period_s, on_stop=(self.stop,))

    def stop(self) -> None:
        """Stop the worker after its current job (blocks up to one fetch); idempotent."""
        self._stop.set()
        if self._worker.is_alive():
            self._worker.join(timeout=self.cfg.fetch_timeout_s + 2)
        self.telemetry.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil success", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", help="node id (overrides [success] node_id)")
    p.add_argument(
        "--detector",
        action="append",
        default=[],
        metavar="TASK=NAME",
        help="detector of a task, e.g. Lift=pixel (repeatable; overrides the config)",
    )
    add_bus_flags(p)
    return p


def load_config(args: argparse.Namespace) -> tuple[SuccessConfig, Any]:
    resolved = resolve(args)
    data = dict(resolved.data)
    table = dict(data.get("success", {}))
    if args.detector:
        detectors = dict(table.get("detectors", {}))
        for item in args.detector:
            task, sep, name = item.partition("=")
            if not sep:
                raise ConfigError(f"--detector {item!r} must look like TASK=NAME")
            detectors[task] = name
        table["detectors"] = detectors
    if args.id:
        table["node_id"] = args.id
    data["success"] = table
    return cfglib.load(SuccessConfig, data, "success"), resolved.bus


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(
        "success", args.verbose, lambda stop: _serve(args, stop), shutdown_grace_s=SHUTDOWN_GRACE_S
    )


def _serve(args: argparse.Namespace, stop: threading.Event) -> None:
    try:
        cfg, bus_cfg = load_config(args)
        detectors = make_detectors(cfg)
    except ValueError as exc:  # a config the detectors refuse: before joining the bus
        raise ConfigError(str(exc)) from exc
    with Bus(bus_cfg, "success", cfg.node_id) as bus:
        service = SuccessService(cfg, bus, detectors)
        service.start()
        print(f"autoil success {cfg.node_id} tagging {dict(cfg.detectors)}", flush=True)
        service.run(stop)
