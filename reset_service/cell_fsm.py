"""One cell's reset state machine: pure (no bus, no clock; ``now_s`` comes in with every event).

States (``bus.messages.CellState``)::

    down --seen waiting--> resetting                      (first reset: no episode before it)
    ready --episode started--> running --episode ended--> awaiting_tag --tag--> resetting
    resetting --ok result--> verifying --verified--> ready
    resetting --failed / timed out--> resetting (attempt + 1) ... --> operator
    operator --resolved--> resetting (the ``operator`` plan: check what the person did)
    any but operator --actor gone--> down

Contracts (checked exhaustively by ``tests/reset_service/test_cell_fsm.py``):

* at most one plan is outstanding; a new plan is only sent when the previous one failed, timed out
  or the cell is between episodes, so **no episode may start while the cell resets**: an episode
  start or end reported in ``resetting``/``verifying``/``operator`` is a :class:`Violation`;
* **every episode gets exactly one reset**: an episode id is accepted once (duplicates of the
  end, the commit event and the tag are ignored) and triggers one reset sequence, which ends in
  exactly one :class:`ResetCompleted`;
* a failed plan is retried with the same target up to ``max_retries`` times, then one
  :class:`OperatorNeeded` is emitted and nothing more is planned until its resolution.

``verifying`` is entered on an ``ok`` result and left in the same step on its ``verified`` flag:
the actor verifies before it answers (``actors/reset_exec.py``), the state exists so that the
transition and its accounting are explicit.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

Phase = Literal["down", "ready", "running", "awaiting_tag", "resetting", "verifying", "operator"]
Label = Literal["success", "failure", "error", "unknown"]


@dataclass(frozen=True)
class SendPlan:
    """Send a reset plan now. ``new_target``: draw a fresh target (else reuse the last one)."""

    plan_id: str
    attempt: int
    after_episode_id: str | None
    label: Label | None
    """The tag of ``after_episode_id``; None for the first reset, an aborted episode or an
    operator check."""
    operator: bool
    new_target: bool


@dataclass(frozen=True)
class OperatorNeeded:
    request_id: str
    reason: str
    kind: str = "reset_failed"
    """``reset_failed`` (the retries ran out) or ``set_scene`` (a person sets the plan's target
    up: :meth:`CellFSM.escalate`)."""


@dataclass(frozen=True)
class ResetCompleted:
    """The cell reached a verified initial state; an episode may start."""

    plan_id: str
    after_episode_id: str | None
    attempts: int
    """Plans sent for this reset (1 = first try worked)."""
    trigger_s: float
    """When the reset was triggered (tag, first sighting, operator resolution)."""
    done_s: float


@dataclass(frozen=True)
class PlanFailed:
    plan_id: str
    attempt: int
    reason: str
    timed_out: bool


@dataclass(frozen=True)
class Violation:
    what: str


Action = SendPlan | OperatorNeeded | ResetCompleted | PlanFailed | Violation


@dataclass(frozen=True)
class FsmLimits:
    plan_timeout_s: float = 30.0
    """A plan without a result after this long counts as failed (add the bus's slack here)."""
    max_retries: int = 2
    """Failed plans retried before a person is asked (so up to 1 + max_retries plans)."""
    tag_timeout_s: float = 120.0
    """No tag this long after an episode ended: reset anyway with label ``unknown``."""
    episode_timeout_s: float = 900.0
    """Ready or running this long with no episode end: treat the episode as aborted, reset."""


class CellFSM:
    """The reset sequencing of one cell. Every ``on_*`` method returns the actions to take."""

    def __init__(self, cell: str, plan_prefix: str, limits: FsmLimits = FsmLimits()):
        self.cell, self.prefix, self.limits = cell, plan_prefix, limits
        self.phase: Phase = "down"
        self.plan_id: str | None = None
        self.request_id: str | None = None
        self.episode_id: str | None = None
        """The episode being run or awaiting its tag (or the one the running reset follows)."""
        self.attempt = 0
        self._deadline_s = float("inf")
        self._trigger_s = 0.0
        self._label: Label | None = None
        self._seen: deque[str] = deque(maxlen=4096)
        self._n_plans = 0
        self._n_requests = 0

    # --- events --------------------------------------------------------------------------------
    def on_waiting(self, now_s: float) -> list[Action]:
        """The actor says it waits for a plan. Starts the first reset of a cell seen for the
        first time; ignored otherwise (a waiting report may be older than the plan in flight)."""
        if self.phase != "down":
            return []
        return self._start_reset(now_s, None, None, operator=False)

    def on_started(self, now_s: float) -> list[Action]:
        """The actor started an episode (after its last verified reset)."""
        if self.phase == "ready":
            self._enter("running", now_s, self.limits.episode_timeout_s)
            return []
        if self.phase in ("down", "running", "awaiting_tag"):
            if self.phase == "down":
                self._enter("running", now_s, self.limits.episode_timeout_s)
            return []
        return [Violation(f"episode started in {self.phase}")]

    def on_ended(self, episode_id: str, now_s: float) -> list[Action]:
        """An episode ended (actor status or the store's commit event; either may come first)."""
        if episode_id in self._seen:
            return []
        self._seen.append(episode_id)
        if self.phase in ("ready", "running", "down"):
            self.episode_id = episode_id
            self._enter("awaiting_tag", now_s, self.limits.tag_timeout_s)
            return []
        return [Violation(f"episode {episode_id} ended in {self.phase}")]

    def on_tag(self, episode_id: str, label: Label, now_s: float) -> list[Action]:
        """The tag of an episode; starts its reset when this cell awaits exactly that tag."""
        if self.phase != "awaiting_tag" or episode_id != self.episode_id:
            return []
        return self._start_reset(now_s, episode_id, label, operator=False)

    def on_result(
        self, plan_id: str, ok: bool, verified: bool, reason: str, now_s: float
    ) -> list[Action]:
        """The result of a plan; results of other (stale, retried) plans are ignored."""
        if self.phase != "resetting" or plan_id != self.plan_id:
            return []
        if ok:
            self.phase = "verifying"
            if verified:
                return self._complete(now_s)
            reason = reason or "verification failed"
        return self._failed(now_s, reason or "primitive failed", timed_out=False)

    def on_resolved(self, request_id: str, now_s: float) -> list[Action]:
        """A person resolved the operator request: check the cell with an ``operator`` plan."""
        if self.phase != "operator" or request_id != self.request_id:
            return []
        self.request_id = None
        return self._start_reset(now_s, self.episode_id, self._label, operator=True)

    def on_gone(self, now_s: float) -> list[Action]:
        """The cell's actor left the bus: forget the plan in flight; a returning actor's
        waiting report starts a fresh first reset. An open operator request stays open."""
        if self.phase != "operator":
            self.plan_id = None
            self._enter("down", now_s, None)
        return []

    def tick(self, now_s: float) -> list[Action]:
        """Deadlines: plan results, tags, episodes that never ended."""
        if now_s < self._deadline_s:
            return []
        if self.phase == "resetting":
            return self._failed(now_s, "no result within the plan timeout", timed_out=True)
        if self.phase == "awaiting_tag":
            return self._start_reset(now_s, self.episode_id, "unknown", operator=False)
        if self.phase in ("ready", "running"):
            return self._start_reset(now_s, None, None, operator=False)
        return []

    # --- transitions ---------------------------------------------------------------------------
    def _enter(self, phase: Phase, now_s: float, timeout_s: float | None) -> None:
        self.phase = phase
        self._deadline_s = float("inf") if timeout_s is None else now_s + timeout_s

    def _start_reset(
        self, now_s: float, after: str | None, label: Label | None, *, operator: bool
    ) -> list[Action]:
        self._trigger_s, self._label, self.episode_id = now_s, label, after
        self.attempt = 0
        return [self._send(now_s, new_target=not operator, operator=operator)]

    def _send(self, now_s: float, *, new_target: bool, operator: bool) -> SendPlan:
        self._n_plans += 1
        self.plan_id = f"{self.prefix}-{self.cell}-p{self._n_plans}"
        self._enter("resetting", now_s, self.limits.plan_timeout_s)
        return SendPlan(
            self.plan_id, self.attempt, self.episode_id, self._label, operator, new_target
        )

    def _complete(self, now_s: float) -> list[Action]:
        done = ResetCompleted(
            str(self.plan_id), self.episode_id, self.attempt + 1, self._trigger_s, now_s
        )
        self._enter("ready", now_s, self.limits.episode_timeout_s)
        return [done]

    def escalate(self, now_s: float, plan_id: str, reason: str) -> list[Action]:
        """The plan just sent is a person's to carry out (e.g. set the scene to a named target
        state on a cell that cannot restore one): ask the operator instead; their resolution
        starts the ``operator`` check plan, as after failed retries. Ignored for a stale plan."""
        if self.phase != "resetting" or plan_id != self.plan_id:
            return []
        self._n_requests += 1
        self.request_id = f"{self.prefix}-{self.cell}-op{self._n_requests}"
        self.plan_id = None
        self._enter("operator", now_s, None)
        return [OperatorNeeded(self.request_id, reason, kind="set_scene")]

    def _failed(self, now_s: float, reason: str, *, timed_out: bool) -> list[Action]:
        out: list[Action] = [PlanFailed(str(self.plan_id), self.attempt, reason, timed_out)]
        if self.attempt < self.limits.max_retries:
            self.attempt += 1
            out.append(self._send(now_s, new_target=False, operator=False))
            return out
        self._n_requests += 1
        self.request_id = f"{self.prefix}-{self.cell}-op{self._n_requests}"
        self.plan_id = None
        self._enter("operator", now_s, None)
        out.append(
            OperatorNeeded(
                self.request_id, f"{self.attempt + 1} reset attempts failed; last: {reason}"
            )
        )
        return out
