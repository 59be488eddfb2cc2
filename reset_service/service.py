"""``autoil reset``: the reset service — sequences episode -> tag -> reset -> next episode per cell.

    autoil reset --connect tcp/H:7447 [--config fleet.toml] [--accounting FILE]

Listens: cell status (``reset/*/status``), commit events, tags, reset results, operator
resolutions, actor liveliness. Says: reset plans (``reset/{cell}/plan``), operator requests,
the operator queue (queryable ``operator/queue``), ``Metrics`` on ``metrics/reset/{node_id}``,
and the accounting JSON file. One :class:`reset_service.cell_fsm.CellFSM` per cell holds the
sequencing contract; this module only translates bus messages into its events and its actions
into messages. Bus handlers only enqueue; the main loop owns all state (no locks needed).
"""

from __future__ import annotations

import argparse
import collections
import logging
import queue
import secrets
import threading
import time
from dataclasses import replace
from typing import Any

from bus import config as cfglib
from bus import messages as m
from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve
from bus.runner import Exit, run_command, serve
from bus.session import Bus
from reset_service import cell_fsm as fsm
from reset_service.accounting import Accounting
from reset_service.admission import CellAdmission
from reset_service.config import ResetConfig
from reset_service.distributions import ObjectXYScale, Target, TaskDistribution
from telemetry.publisher import TelemetryPublisher
from telemetry.services import ResetTelemetry

SHUTDOWN_GRACE_S = 30.0
"""After SIGTERM/SIGINT the service ends within this long, also when its shutdown is stuck
(``bus.flags.stop_on_signals``): it holds no data that a later stop would still deliver."""

log = logging.getLogger("autoil.reset")
_SLACK_S = 5.0


class ResetService:
    """The service's state and its translation layer (see module docstring)."""

    def __init__(self, bus: Bus, cfg: ResetConfig, clock: Any = time.monotonic):
        self.bus, self.cfg, self.clock = bus, cfg, clock
        self.prefix = f"{cfg.node_id}-{secrets.token_hex(3)}"
        self.limits = fsm.FsmLimits(
            cfg.timeout_s + _SLACK_S, cfg.max_retries, cfg.tag_timeout_s, cfg.episode_timeout_s
        )
        self.cells: dict[str, fsm.CellFSM] = {}
        self.targets: dict[str, Target] = {}
        self.dists: dict[str, TaskDistribution] = {}
        self.labels: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.cell_of: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.open_requests: dict[str, m.OperatorRequest] = {}
        self.accounting = Accounting(cfg.accounting_path)
        self.inbox: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=10_000)
        self.dropped = 0
        self.deferred_start: dict[str, float] = {}
        """Cells whose ``running`` report came while a plan was outstanding: the report may have
        overtaken the plan's result (different keys are not ordered); judged when it arrives."""
        self._fetcher: queue.Queue[str] = queue.Queue(maxsize=1000)
        self.scene_notes: dict[str, str] = {}
        """What an operator is shown for an explicit target (``explicit_by_operator``)."""
        self.telemetry = ResetTelemetry(TelemetryPublisher(bus, cfg.node_id))
        self.admission = CellAdmission(cfg, bus.count_error)
        self.refused = self.admission.refused
        """Messages refused, by why (reset_service.admission)."""
        for cell in cfg.cells:
            self._fsm(cell)

    # --- wiring ----------------------------------------------------------------------------------
    def start(self) -> None:
        """Declare subscriptions, the operator queue and the explicit-state fetcher thread."""
        k, put, own = self.bus.keys, self._enqueue, self.admission.on_own_key
        self.bus.subscribe(
            k.cell_status_all(),
            m.CellStatus,
            lambda key, s: put("status", s) if own(key, s, k.cell_status) else None,
        )
        self.bus.subscribe(k.committed_all(), m.EpisodeCommitted, lambda _k, c: put("commit", c))
        self.bus.subscribe(k.tags_all(), m.Tag, lambda _k, t: put("tag", t))
        self.bus.subscribe(
            k.reset_results_all(),
            m.ResetResult,
            lambda key, r: put("result", r) if own(key, r, k.reset_result) else None,
        )
        self.bus.subscribe(
            k.operator_resolutions_all(), m.OperatorResolution, lambda _k, r: put("resolved", r)
        )
        self.bus.on_liveliness(
            lambda role, node, up: put("up" if up else "gone", node) if role == "actor" else None
        )
        self.bus.queryable(
            k.operator_queue(),
            None,
            lambda _k, _r: m.OperatorQueue(
                node_id=self.cfg.node_id,
                requests=tuple(dict(self.open_requests).values()),
                t_unix_ns=time.time_ns(),
            ),
        )
        for path in self.cfg.explicit_episode_files:
            self._add_explicit_file(path)
        for episode_id in self.cfg.explicit_episode_ids:
            self._add_explicit_episode(episode_id)
        if self.cfg.explicit_from_failures:
            threading.Thread(target=self._fetch_loop, name="reset-fetch", daemon=True).start()

    def _enqueue(self, kind: str, msg: Any) -> None:
        try:
            self.inbox.put_nowait((kind, msg))
        except queue.Full:  # counted; the FSM timeouts recover the sequencing
            self.dropped += 1

    def _fsm(self, cell: str) -> fsm.CellFSM:
        if cell not in self.cells:
            self.cells[cell] = fsm.CellFSM(cell, self.prefix, self.limits)
            self.accounting.cell(cell)
        return self.cells[cell]

    def _dist(self, task: str) -> TaskDistribution:
        if task not in self.dists:
            c = self.cfg
            variant = ObjectXYScale(c.variant_scale) if c.variant_scale > 0 else None
            self.dists[task] = TaskDistribution(
                task,
                seed=c.seed + len(self.dists),
                seed0=c.seed0 + 10_000_000 * len(self.dists),
                explicit_fraction=c.explicit_fraction,
                variant=variant,
                variant_fraction=c.variant_fraction,
                near_radius=c.explicit_near_radius_m,
            )
        return self.dists[task]

    # --- events -> FSM ---------------------------------------------------------------------------
    def step(self, wait_s: float = 0.1) -> None:
        """Handle every queued event (waiting up to ``wait_s`` for the first), then deadlines."""
        try:
            item = self.inbox.get(timeout=wait_s)
        except queue.Empty:
            item = None
        while item is not None:
            self._handle(*item)
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                item = None
        now = self.clock()
        for cell, f in list(self.cells.items()):
            if now - self.deferred_start.get(cell, now) > _SLACK_S:  # no result explained it
                self.deferred_start.pop(cell)
                self._apply(cell, f.on_started(now))
            self._apply(cell, f.tick(now))

    def _handle(self, kind: str, msg: Any) -> None:
        now = self.clock()
        if kind == "up":
            parked = self.admission.up(msg)
            if parked is not None:
                self._handle("status", parked)
            return
        if kind == "gone":
            self.admission.gone(msg)
        if kind == "status" and self.admission.admits(msg, self.cells, len(self.cells)):
            f = self._fsm(msg.cell)
            if msg.state == "ready":
                self._apply(msg.cell, f.on_waiting(now))
            elif msg.state == "running" and f.phase == "resetting":
                self.deferred_start[msg.cell] = now  # may overtake its result (another key)
            elif msg.state == "running":
                self._apply(msg.cell, f.on_started(now))
            elif msg.state == "awaiting_tag" and msg.episode_id:
                self._ended(msg.cell, msg.episode_id, now)
        elif kind == "commit" and msg.meta.cell in self.cells:
            self._ended(msg.meta.cell, msg.meta.episode_id, now)
        elif kind == "tag":
            self._remember(self.labels, msg.episode_id, msg.label)
            cell = self.cell_of.get(msg.episode_id)
            if cell is not None:
                self._apply(cell, self.cells[cell].on_tag(msg.episode_id, msg.label, now))
            if msg.label == "failure" and self.cfg.explicit_from_failures:
                self._queue_fetch(msg.episode_id)
        elif kind == "result" and msg.cell in self.cells:
            self.telemetry.result(msg)
            self._drop_refused(msg)
            self._apply(
                msg.cell,
                self.cells[msg.cell].on_result(msg.plan_id, msg.ok, msg.verified, msg.reason, now),
            )
            if self.cells[msg.cell].phase != "resetting" and msg.cell in self.deferred_start:
                self.deferred_start.pop(msg.cell)
                self._apply(msg.cell, self.cells[msg.cell].on_started(now))
        elif kind == "resolved":
            self._resolved(msg, now)
        elif kind == "gone" and msg in self.cells:
            self._apply(msg, self.cells[msg].on_gone(now))
        elif kind == "explicit":
            task, target_id, state = msg
            if self._dist(task).explicit.add(target_id, state):
                log.info("explicit initial state %s added for %s", target_id, task)

    def _drop_refused(self, res: m.ResetResult) -> None:
        """A target the cell refused as data that does not fit its model (a stored state whose
        model is not the cell's) never will: drop it from its task's explicit states and let the
        cell's next plan (the retry included) draw a new target, instead of retrying it up to an
        operator request."""
        target_id = res.details.get("refused_target")
        held = self.targets.get(res.cell)
        if not target_id or held is None or held.params.get("near_of", held.target_id) != target_id:
            return
        del self.targets[res.cell]
        for dist in self.dists.values():
            if dist.explicit.discard(target_id):
                log.warning("%s refused target %s: dropped (%s)", res.cell, target_id, res.reason)

    def _ended(self, cell: str, episode_id: str, now: float) -> None:
        f = self.cells[cell]
        new = episode_id not in self.cell_of
        self._remember(self.cell_of, episode_id, cell)
        self._apply(cell, f.on_ended(episode_id, now))
        if new and f.episode_id == episode_id:
            self.accounting.cell(cell).episodes += 1
        if episode_id in self.labels:
            self._apply(cell, f.on_tag(episode_id, self.labels[episode_id], now))  # type: ignore[arg-type]

    def _resolved(self, res: m.OperatorResolution, now: float) -> None:
        req = self.open_requests.pop(res.request_id, None)
        if req is None:
            return
        self.telemetry.operator(len(self.open_requests))
        acc = self.accounting.cell(req.cell)
        acc.operator_resolutions += 1
        acc.operator_s += res.seconds
        log.info(
            "operator %s resolved %s on %s in %.1f s",
            res.operator,
            req.request_id,
            req.cell,
            res.seconds,
        )
        self._apply(req.cell, self.cells[req.cell].on_resolved(res.request_id, now))

    @staticmethod
    def _remember(d: collections.OrderedDict, key: str, value: str, cap: int = 100_000) -> None:
        d[key] = value
        d.move_to_end(key)
        while len(d) > cap:
            d.popitem(last=False)

    # --- FSM actions -> bus ----------------------------------------------------------------------
    def _apply(self, cell: str, actions: list[fsm.Action]) -> None:
        acc = self.accounting.cell(cell) if actions else None
        for a in actions:
            if isinstance(a, fsm.SendPlan):
                if self._send_plan(cell, a):
                    acc.plans += 1
                    acc.retries += a.attempt > 0
            elif isinstance(a, fsm.PlanFailed):
                acc.failures += 1
                acc.timeouts += a.timed_out
                log.warning(
                    "%s: plan %s failed (attempt %d): %s", cell, a.plan_id, a.attempt, a.reason
                )
            elif isinstance(a, fsm.OperatorNeeded):
                self._request_operator(cell, a)
                acc.operator_requests += 1
            elif isinstance(a, fsm.ResetCompleted):
                self.accounting.completed(
                    cell, a.done_s - a.trigger_s, a.after_episode_id is not None
                )
            elif isinstance(a, fsm.Violation):
                acc.violations += 1
                log.error("%s: sequencing violation: %s", cell, a.what)

    def _send_plan(self, cell: str, a: fsm.SendPlan) -> bool:
        """Send the plan; False when a person carries it out instead (``explicit_by_operator``)."""
        task = self.cfg.task_of(cell)
        if a.new_target or cell not in self.targets:
            self.targets[cell] = self._dist(task).draw()
        target = self.targets[cell]
        if a.operator:
            primitive = "operator"
        elif a.after_episode_id is None or a.label is None:
            primitive = self.cfg.primitive(task, "first")
        else:
            primitive = self.cfg.primitive(task, "success" if a.label == "success" else "failure")
        if a.attempt > 0 and primitive == "pick_and_place":
            primitive = self.cfg.pick_retry
        if self.cfg.explicit_by_operator and not a.operator and target.state is not None:
            # a person sets the scene to the named state; their resolution sends the check plan
            of = target.params.get("near_of", target.target_id)
            near = target.params.get("near_radius")
            why = (
                f"set the scene to {target.target_id}"
                + (f" (within {near} m of {of}'s objects)" if near else "")
                + (f": {self.scene_notes[of]}" if of in self.scene_notes else "")
            )
            self._apply(cell, self.cells[cell].escalate(self.clock(), a.plan_id, why))
            return False
        plan = m.ResetPlan(
            plan_id=a.plan_id,
            cell=cell,
            primitive=primitive,
            target_id=target.target_id,
            target=target.state,
            timeout_s=self.cfg.timeout_s,
            attempt=a.attempt,
            after_episode_id=a.after_episode_id,
            params=dict(target.params),
        )
        self.bus.put(self.bus.keys.reset_plan(cell), plan)
        self.telemetry.plan(plan)
        log.info(
            "%s: plan %s %s -> %s (attempt %d, after %s %s)",
            cell,
            a.plan_id,
            primitive,
            target.target_id,
            a.attempt,
            a.after_episode_id,
            a.label,
        )
        return True

    def _request_operator(self, cell: str, a: fsm.OperatorNeeded) -> None:
        req = m.OperatorRequest(
            request_id=a.request_id,
            cell=cell,
            kind=a.kind,
            reason=a.reason[:500],
            t_unix_ns=time.time_ns(),
        )
        self.open_requests[a.request_id] = req
        self.bus.put(self.bus.keys.operator_request(a.request_id), req)
        self.telemetry.operator(len(self.open_requests), req)
        log.warning("%s: operator needed (%s): %s", cell, a.request_id, a.reason)

    # --- explicit states -------------------------------------------------------------------------
    def _add_explicit_file(self, path: str) -> None:
        from episodes.format import read_episode

        self._add_explicit(read_episode(path), f"explicit_episode_files: {path}")

    def _add_explicit_episode(self, episode_id: str) -> None:
        """The initial state of a stored episode, fetched now (ConfigError when it cannot be)."""
        from episodes.store_client import fetch_episode

        try:
            ep = fetch_episode(self.bus, episode_id, timeout_s=30.0)
        except (BusError, MessageError, OSError, ValueError) as exc:
            raise ConfigError(
                f"explicit_episode_ids: cannot fetch {episode_id} from the store: {exc}"
            ) from exc
        self._add_explicit(ep, f"explicit_episode_ids: {episode_id}")

    def _add_explicit(self, ep: Any, where: str) -> None:
        """A stored episode's initial state as the explicit target ``ep-ID``, with what an
        operator is shown for it; ConfigError naming ``where`` when it has none."""
        if ep.initial_state is None:
            raise ConfigError(f"{where} has no initial state")
        target_id = f"ep-{ep.meta.episode_id}"
        self._dist(ep.meta.task).explicit.add(target_id, ep.initial_state)
        self.scene_notes[target_id] = scene_note(ep)

    def _queue_fetch(self, episode_id: str) -> None:
        try:
            self._fetcher.put_nowait(episode_id)
        except queue.Full:
            self.dropped += 1

    def _fetch_loop(self) -> None:
        """Thread: fetch failed episodes from the store; hand their initial states to the loop."""
        from episodes.store_client import fetch_episode

        while True:
            episode_id = self._fetcher.get()
            try:
                ep = fetch_episode(self.bus, episode_id, timeout_s=10.0)
            except Exception as exc:  # the store may be busy or gone: skip this one
                log.warning("cannot fetch failed episode %s: %s", episode_id, exc)
                continue
            if ep.initial_state is not None:
                self._enqueue("explicit", (ep.meta.task, f"ep-{episode_id}", ep.initial_state))

    # --- loop ------------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop``; writes accounting and publishes metrics every interval."""
        send = self.bus.publisher(
            self.bus.keys.metrics("reset", self.cfg.node_id), best_effort=True
        )
        last, n = 0.0, 0

        def step() -> dict[str, str]:
            nonlocal last, n
            self.step(0.1)
            if self.clock() - last >= self.cfg.metrics_interval_s:
                last, n = self.clock(), n + 1
                self.accounting.write()
                send(
                    m.Metrics(
                        role="reset",
                        node_id=self.cfg.node_id,
                        step=n,
                        values=self.accounting.flat_metrics(),
                        t_unix_ns=time.time_ns(),
                    )
                )
            return {
                "state": "serving",
                "cells": str(len(self.cells)),
                "open_requests": str(len(self.open_requests)),
            }

        serve(
            self.bus,
            stop,
            step,
            state="serving",
            on_stop=(self._write_accounting, self.telemetry.close),
        )

    def _write_accounting(self) -> None:
        """The accounting file as it is now (at the end: whatever changed since the last write)."""
        self.accounting.dirty = True
        self.accounting.write()


def scene_note(ep: Any) -> str:
    """The scene a stored episode started from, in words an operator can set up: its first
    observation's object and end-effector positions (what the cell recorded)."""
    parts = []
    for key in ("object", "robot0_eef_pos"):
        arr = ep.steps.obs.get(key)
        if arr is not None and len(arr):
            values = ", ".join(f"{v:.3f}" for v in arr[0][:3])
            parts.append(f"{key}[:3] = ({values})")
    where = "; ".join(parts) or "no positions recorded"
    return f"the first observation of episode {ep.meta.episode_id} ({where})"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil reset", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", dest="node_id", help="node id (overrides [reset] node_id)")
    p.add_argument("--cell", dest="cells", action="append", help="cell to coordinate (repeatable)")
    p.add_argument("--accounting", dest="accounting_path", help="accounting JSON file")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(
        "reset",
        args.verbose,
        lambda stop: _serve(args, stop),
        exits=(Exit((BusError, ConfigError, ValueError, OSError)),),
        shutdown_grace_s=SHUTDOWN_GRACE_S,
    )


def _serve(args: argparse.Namespace, stop: threading.Event) -> None:
    resolved = resolve(args)
    cfg = cfglib.load(ResetConfig, resolved.data, "reset")
    flags = {k: v for k in ("node_id", "accounting_path") if (v := getattr(args, k))}
    if args.cells:
        flags["cells"] = tuple(args.cells)
    cfg = replace(cfg, **flags)
    with Bus(resolved.bus, "reset", cfg.node_id) as bus:
        service = ResetService(bus, cfg)
        service.start()
        print(
            f"autoil reset: serving as {cfg.node_id} (accounting {cfg.accounting_path})", flush=True
        )
        service.run(stop)
