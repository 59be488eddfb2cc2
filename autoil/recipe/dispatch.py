"""The fleet recipe's dispatcher: a stage's trials leased to whatever cells join, one at a time.

A joined cell (``autoil actor --join``, :mod:`actors.join`) asks ``recipe/lease`` for work; the
:class:`Dispatcher` answers with the next pending trial the cell can run (``why_not`` says by
name why it gets none) and holds the trial as *leased* while the cell's heartbeat names it. When
the cell says it has finished, the trial is *delivering* (its episode is in the cell's spool)
while that cell stays alive; the store's commit makes it *done*. A lease not renewed for
``lease_s`` (the cell died, was cut off, or stalled), a delivering trial whose cell fell silent
for ``lease_s``, or a cell id taken over by a new process puts the trial back at the head of the
queue, and another cell runs it. A trial that committed twice counts once: its first episode
(:mod:`episodes.trials`). Every decision happens under one lock in the query callback, so the
dispatcher costs a dictionary update per request (bench/dispatch_bench.py measures it).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from bus.errors import ValidationError
from bus.liveness import Heartbeat
from bus.messages import CellOffer, LeaseReply, LeaseRequest, Trial
from bus.messages import Heartbeat as HeartbeatMsg

TOKEN_GRACE_S = 2.5
"""After a cell's liveliness token vanished (its process died, or Zenoh dropped its cut-off
session), its trials go back once no heartbeat of it came for this long: a twin process under
the same id that exits drops the shared token too, and the live one's heartbeats keep its own."""
GONE_S = 5.0
"""See ``Dispatcher.gone_s``: a restarted cell (the simulator takes ~10 s to build) is taken."""

WhyNot = Callable[[CellOffer, Trial], str]
"""(a cell's offer, a trial) -> why the cell cannot run it, "" when it can."""


@dataclass
class _Cell:
    offer: CellOffer
    seen: float
    trial: str = ""
    """The trial it holds a lease on ("" none)."""
    refused: str = ""
    """Why it got no trial when it last asked."""
    barred: dict[tuple[str, str], str] = field(default_factory=dict)
    """(checkpoint policy, version) it gave back -> why."""
    finished: int = 0
    token_lost: float | None = None
    """When its liveliness token vanished (None: it holds one, or never did)."""


@dataclass
class _Trial:
    trial: Trial
    state: str = "pending"  # pending | leased | delivering | done
    cell: str = ""
    instance: str = ""
    renewed: float = 0.0
    issued: int = 0
    committed_by: str = ""


class Dispatcher:
    """Leases the trials of the current stage to the cells on the bus (module docstring)."""

    def __init__(
        self,
        bus: Any,
        *,
        lease_s: float = 30.0,
        heartbeat: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ):
        """``clock``: seconds, monotonic (tests pass their own)."""
        self.bus, self.lease_s, self.clock = bus, float(lease_s), clock
        self.gone_s = min(self.lease_s, GONE_S)
        """A cell id's process counts as gone once silent this long (it heartbeats every
        second): a second process under its id is refused before, takes over after."""
        self._lock = threading.Lock()
        self.cells: dict[str, _Cell] = {}
        self.trials: dict[str, _Trial] = {}
        self.pending: deque[str] = deque()
        self.active: dict[str, set[str]] = {}
        """cell -> ids of its trials that are leased or delivering (what its heartbeats renew)."""
        self.left = 0
        """Trials of the stage not done."""
        self.stage = ""
        self.why_not: WhyNot = lambda _o, _t: ""
        self.events: list[str] = []
        """What happened since the run loop last printed (joins, expiries, refusals)."""
        self.stats = {"requests": 0, "leases": 0, "expired": 0, "late": 0, "refused_ids": 0}
        self.hb = Heartbeat(bus, state="between-stages") if heartbeat else None
        bus.queryable(bus.keys.recipe_lease_all(), LeaseRequest, self._on_request)
        bus.subscribe(bus.keys.heartbeats_of("actor"), HeartbeatMsg, self._on_heartbeat)
        bus.on_liveliness(self._on_token)

    # -- the bus side (Zenoh's threads) ----------------------------------------------------------
    def _on_request(self, key: str, req: LeaseRequest | None) -> LeaseReply:
        assert req is not None  # the queryable requires a payload
        # the cell is the key's (a router binds it to the cell's identity), never only the body's
        if self.bus.keys.parse_last(key, "cell") != req.offer.cell:
            raise ValidationError(
                f"a lease request on {key[:200]} names cell {req.offer.cell!r}: a cell asks "
                "on its own key"
            )
        now = self.clock()
        with self._lock:
            self.stats["requests"] += 1
            o = req.offer
            c = self.cells.get(o.cell)
            if c is not None and c.offer.instance != o.instance:
                if now - c.seen < self.gone_s:
                    self.stats["refused_ids"] += 1
                    return LeaseReply(
                        refused=True,
                        reason=(
                            f"cell id {o.cell} is in use by another running actor (instance "
                            f"{c.offer.instance} on {c.offer.host or 'an unknown host'}, seen "
                            f"{now - c.seen:.0f} s ago): give each cell its own --cell"
                        ),
                    )
                self._lose_cell(c, f"replaced by a new process ({o.instance})")
                c = None
            if c is None:
                c = self.cells[o.cell] = _Cell(o, now)
                self.events.append(f"cell {o.cell} joined ({o.host or '?'}, {o.cpu or '?'})")
            c.seen = now
            if req.hello:  # it may join; its real offer comes once its simulator is built
                return LeaseReply(wait_s=0.0, reason="welcome")
            c.offer = o
            if req.finished:
                self._finished(c, req, now)
            held = self.trials.get(c.trial)
            if held is not None and held.state == "leased" and held.instance == o.instance:
                held.renewed = now  # it asks again while holding it: the reply was lost
                return LeaseReply(trial=replace(held.trial, lease_s=self.lease_s))
            return self._lease(c, now)

    def _lease(self, c: _Cell, now: float) -> LeaseReply:
        if not self.pending:
            why = (
                f"stage {self.stage}: every trial is taken ({self.left} still running)"
                if self.left
                else "between stages"
            )
            return LeaseReply(wait_s=1.0, reason=why)
        t = self.trials[self.pending[0]]  # a stage's trials need the same cell: check one
        why = self._why_not(c, t.trial)
        if why:
            if why != c.refused:
                self.events.append(f"cell {c.offer.cell} gets no trials of {self.stage}: {why}")
            c.refused = why
            return LeaseReply(wait_s=2.0, reason=why)
        c.refused = ""
        self.pending.popleft()
        t.state, t.cell, t.instance, t.renewed = "leased", c.offer.cell, c.offer.instance, now
        self.active.setdefault(t.cell, set()).add(t.trial.trial_id)
        t.issued += 1
        c.trial = t.trial.trial_id
        self.stats["leases"] += 1
        return LeaseReply(trial=replace(t.trial, lease_s=self.lease_s))

    def _why_not(self, c: _Cell, trial: Trial) -> str:
        barred = c.barred.get((trial.checkpoint_policy, trial.version))
        if barred:
            return f"it gave back a trial of {trial.checkpoint_policy}.{trial.version}: {barred}"
        return self.why_not(c.offer, trial)

    def _finished(self, c: _Cell, req: LeaseRequest, now: float) -> None:
        t = self.trials.get(req.finished)
        if c.trial == req.finished:
            c.trial = ""
        if t is None or t.state != "leased" or t.instance != c.offer.instance:
            if t is not None and t.state != "done":
                self.stats["late"] += 1  # its lease had expired: a copy may commit, counted once
            return
        if req.failed:
            c.barred[(t.trial.checkpoint_policy, t.trial.version)] = req.failed[:300]
            self._requeue(t, f"{c.offer.cell} gave it back: {req.failed[:300]}")
            return
        t.state, t.renewed = "delivering", now
        c.finished += 1

    def _on_heartbeat(self, key: str, msg: HeartbeatMsg) -> None:
        now = self.clock()
        with self._lock:
            c = self.cells.get(msg.node_id)
            if c is None or msg.info.get("instance") != c.offer.instance:
                return
            c.seen = now
            for tid in self.active.get(msg.node_id, ()):
                t = self.trials[tid]
                if t.instance != c.offer.instance:
                    continue
                if t.state == "delivering" or (
                    t.state == "leased"
                    and msg.info.get("trial") == t.trial.trial_id
                    and msg.state != "stalled"
                ):
                    t.renewed = now

    def _on_token(self, role: str, node: str, up: bool) -> None:
        if role != "actor":
            return
        with self._lock:
            c = self.cells.get(node)
            if c is not None:
                c.token_lost = None if up else self.clock()

    # -- the run loop's side ---------------------------------------------------------------------
    def _requeue(self, t: _Trial, why: str) -> None:
        """Back at the head of the queue (the caller holds the lock)."""
        self._release(t)
        t.state, t.cell, t.instance = "pending", "", ""
        self.pending.appendleft(t.trial.trial_id)
        self.stats["expired"] += 1
        self.events.append(f"trial {t.trial.trial_id}: {why}; back in the queue")

    def _release(self, t: _Trial) -> None:
        """``t`` is no longer its cell's (the caller holds the lock)."""
        self.active.get(t.cell, set()).discard(t.trial.trial_id)
        cell = self.cells.get(t.cell)
        if cell is not None and cell.trial == t.trial.trial_id:
            cell.trial = ""

    def _lose_cell(self, c: _Cell, why: str) -> None:
        for tid in sorted(self.active.get(c.offer.cell, ())):
            t = self.trials[tid]
            if t.instance == c.offer.instance:
                self._requeue(t, f"{c.offer.cell} {why}")

    def open_stage(self, stage: str, trials: list[Trial], why_not: WhyNot) -> None:
        """Make ``trials`` the ones to lease (those of the previous stage are forgotten)."""
        with self._lock:
            self.stage, self.why_not = stage, why_not
            self.trials = {t.trial_id: _Trial(t) for t in trials}
            self.pending = deque(t.trial_id for t in trials)
            self.active, self.left = {}, len(self.trials)
            for c in self.cells.values():
                c.trial, c.refused = "", ""

    def tick(self, committed: Mapping[str, str]) -> int:
        """Mark ``committed`` ({trial id: cell that committed it first}) done and expire
        stale leases; returns how many trials are not done."""
        now = self.clock()
        with self._lock:
            for tid, cell in committed.items():
                t = self.trials.get(tid)
                if t is None or t.state == "done":
                    continue
                if t.state == "pending":
                    self.pending.remove(tid)
                self._release(t)
                t.state, t.committed_by = "done", cell
                self.left -= 1
            for c in self.cells.values():  # a process gone: no need to wait out its lease
                lost = c.token_lost
                if lost is not None and now - lost > TOKEN_GRACE_S and c.seen < lost:
                    c.token_lost = None
                    self._lose_cell(c, "is gone (its liveliness token dropped)")
            stale = [
                self.trials[tid]
                for held in self.active.values()
                for tid in held
                if now - self.trials[tid].renewed > self.lease_s
            ]
            for t in stale:
                if t.state in ("leased", "delivering"):
                    what = "lease" if t.state == "leased" else "delivery"
                    self._requeue(
                        t,
                        f"{t.cell}'s {what} expired (no heartbeat from it for "
                        f"{now - t.renewed:.0f} s)",
                    )
            left = self.left
            if self.hb is not None:
                self.hb.tick(
                    "dispatching" if left else "between-stages",
                    stage=self.stage,
                    progress=f"{len(self.trials) - left}/{len(self.trials)}",
                )
            return left

    def take_events(self) -> list[str]:
        with self._lock:
            out, self.events = self.events, []
            return out

    def live_cells(self, within_s: float | None = None) -> list[str]:
        """Cells seen (a request or a heartbeat) within ``within_s`` (default ``lease_s``)."""
        now, limit = self.clock(), self.lease_s if within_s is None else within_s
        with self._lock:
            return sorted(c for c, x in self.cells.items() if now - x.seen < limit)

    def refusals(self) -> dict[str, str]:
        """{live cell: why it got no trial when it last asked} of the cells that got none."""
        now = self.clock()
        with self._lock:
            return {
                k: c.refused
                for k, c in sorted(self.cells.items())
                if c.refused and now - c.seen < self.lease_s
            }

    def placement(self) -> dict[str, dict[str, Any]]:
        """{cell: {trials it committed first, host, cpu}} of the current stage."""
        with self._lock:
            out: dict[str, dict[str, Any]] = {}
            for t in self.trials.values():
                if t.state == "done" and t.committed_by:
                    c = self.cells.get(t.committed_by)
                    row = out.setdefault(
                        t.committed_by,
                        {
                            "trials": 0,
                            "host": c.offer.host if c else "",
                            "cpu": c.offer.cpu if c else "",
                        },
                    )
                    row["trials"] += 1
            return dict(sorted(out.items()))

    def reissued(self) -> int:
        """Trials of the current stage leased more than once."""
        with self._lock:
            return sum(max(0, t.issued - 1) for t in self.trials.values())

    def close(self) -> None:
        if self.hb is not None:
            self.hb.stop()
