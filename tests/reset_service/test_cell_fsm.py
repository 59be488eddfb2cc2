"""The cell state machine, exhaustively: every event sequence up to a depth, invariants checked
after every step (no episode during a reset, exactly one reset per episode, retry then operator)."""

from __future__ import annotations

import copy
import itertools

from reset_service import cell_fsm as fsm

LIMITS = fsm.FsmLimits(
    plan_timeout_s=10.0, max_retries=2, tag_timeout_s=50.0, episode_timeout_s=1000.0
)


def _events(f: fsm.CellFSM) -> list[tuple[str, tuple]]:
    """Every event the world may send now, including stale and adversarial ones."""
    out = [
        ("waiting", ()),
        ("started", ()),
        ("ended", ("e1",)),
        ("ended", ("e2",)),
        ("tag", ("e1", "success")),
        ("tag", ("e2", "failure")),
        ("gone", ()),
        ("tick+11", ()),
    ]
    if f.plan_id:
        out += [
            ("result", (f.plan_id, True, True)),
            ("result", (f.plan_id, False, False)),
            ("result", (f.plan_id, True, False)),
        ]
    out.append(("result", ("stale", True, True)))
    if f.request_id:
        out.append(("resolved", (f.request_id,)))
    return out


def _apply(f: fsm.CellFSM, ev: tuple[str, tuple], now: float) -> tuple[list, float]:
    name, args = ev
    if name == "tick+11":
        now += 11.0
        return f.tick(now), now
    if name == "result":
        return f.on_result(*args, "", now), now
    return getattr(f, f"on_{name}")(*args, now), now


def _check(trace: list[tuple[str, str, fsm.CellFSM, list]]) -> None:
    """Invariants over one trace: (event, phase before, machine after, actions)."""
    completed: dict[str, int] = {}
    for name, before, f, actions in trace:
        plans = [a for a in actions if isinstance(a, fsm.SendPlan)]
        assert len(plans) <= 1, "two plans in one step"
        failed = any(isinstance(a, fsm.PlanFailed) for a in actions)
        if plans and before == "resetting":
            assert failed, "a second plan while one is outstanding"
            assert plans[0].attempt == f.attempt > 0 and not plans[0].new_target
        for a in actions:
            if isinstance(a, fsm.ResetCompleted):
                assert f.phase == "ready" and before == "resetting"
                if a.after_episode_id is not None:
                    completed[a.after_episode_id] = completed.get(a.after_episode_id, 0) + 1
                    assert completed[a.after_episode_id] == 1, "two resets for one episode"
                assert 1 <= a.attempts <= LIMITS.max_retries + 1
        if plans:
            assert plans[0].attempt <= LIMITS.max_retries and f.phase == "resetting"
        if any(isinstance(a, fsm.OperatorNeeded) for a in actions):
            assert f.phase == "operator" and f.attempt == LIMITS.max_retries and not plans
        if name in ("started", "ended") and before in ("resetting", "verifying", "operator"):
            assert f.phase == before, "an episode event changed a resetting cell"
            if name == "started" or actions:
                assert any(isinstance(a, fsm.Violation) for a in actions), "episode during reset"
        if f.phase == "ready":
            assert before in ("ready", "resetting"), "ready without a verified reset"
        if f.phase == "resetting":
            assert f.plan_id is not None


def test_exhaustive_sequences_keep_the_contract() -> None:
    depth, n = 9, 0
    frontier = [(fsm.CellFSM("c", "t", LIMITS), 0.0, [])]
    for _ in range(depth):
        nxt = []
        for f, now, trace in frontier:
            for ev in _events(f):
                g = copy.deepcopy(f)
                actions, t = _apply(g, ev, now)
                tr = trace + [(ev[0], f.phase, g, actions)]
                _check(tr)
                n += 1
                nxt.append((g, t, tr))
        # keep the search finite: dedupe on the observable state
        seen, frontier = set(), []
        for g, t, tr in nxt:
            key = (g.phase, g.plan_id, g.request_id, g.episode_id, g.attempt, tuple(g._seen))
            if key not in seen:
                seen.add(key)
                frontier.append((g, t, tr))
    assert n > 15_000


def _ok(f: fsm.CellFSM, now: float) -> list:
    return f.on_result(f.plan_id, True, True, "", now)


def test_happy_path_one_reset_per_episode() -> None:
    f = fsm.CellFSM("c", "t", LIMITS)
    [plan] = f.on_waiting(0.0)
    assert plan.after_episode_id is None and plan.new_target and f.phase == "resetting"
    assert isinstance(_ok(f, 1.0)[0], fsm.ResetCompleted) and f.phase == "ready"
    for i in range(3):
        assert f.on_started(2.0 + i) == [] and f.phase == "running"
        assert f.on_ended(f"e{i}", 3.0 + i) == [] and f.phase == "awaiting_tag"
        assert f.on_ended(f"e{i}", 3.1 + i) == []  # the commit event after the status: ignored
        [p] = f.on_tag(f"e{i}", "failure", 4.0 + i)
        assert p.after_episode_id == f"e{i}" and p.label == "failure" and p.attempt == 0
        assert f.on_tag(f"e{i}", "failure", 4.1 + i) == []  # duplicate tag
        [done] = _ok(f, 5.0 + i)
        assert done.after_episode_id == f"e{i}" and done.done_s - done.trigger_s == 1.0


def test_retries_then_operator_then_continues() -> None:
    f = fsm.CellFSM("c", "t", LIMITS)
    f.on_waiting(0.0)
    first = f.plan_id
    a = f.on_result(first, False, False, "injected", 1.0)
    assert isinstance(a[0], fsm.PlanFailed) and a[1].attempt == 1 and not a[1].new_target
    assert f.on_result(first, True, True, "", 1.5) == []  # stale result of the failed plan
    a = f.tick(1.0 + LIMITS.plan_timeout_s + 0.1)  # attempt 1 times out
    assert a[0].timed_out and a[1].attempt == 2
    a = f.on_result(f.plan_id, True, False, "", 20.0)  # ran but did not verify
    assert isinstance(a[-1], fsm.OperatorNeeded) and f.phase == "operator"
    assert f.on_started(21.0) and isinstance(f.on_started(21.0)[0], fsm.Violation)
    assert f.tick(10_000.0) == []  # waits for the person, however long
    [p] = f.on_resolved(f.request_id, 30.0)
    assert p.operator and p.attempt == 0
    [done] = _ok(f, 31.0)
    assert done.attempts == 1 and f.phase == "ready"


def test_missing_tag_resets_anyway_and_actor_loss() -> None:
    f = fsm.CellFSM("c", "t", LIMITS)
    f.on_waiting(0.0)
    _ok(f, 0.5)
    f.on_ended("e1", 1.0)
    [p] = f.tick(1.0 + LIMITS.tag_timeout_s)
    assert p.label == "unknown" and p.after_episode_id == "e1"
    f.on_gone(2.0)
    assert f.phase == "down" and f.on_result(p.plan_id, True, True, "", 3.0) == []
    assert len(f.on_waiting(4.0)) == 1


def test_plan_ids_unique() -> None:
    f = fsm.CellFSM("c", "t", LIMITS)
    ids = []
    for i in range(20):
        f.on_waiting(float(i)) if f.phase == "down" else None
        ids.append(f.plan_id)
        f.on_result(f.plan_id, False, False, "x", float(i))
        if f.phase == "operator":
            f.on_resolved(f.request_id, float(i))
    assert len(set(ids)) == len(ids)
    assert list(itertools.islice(ids, 1)) == ["t-c-p1"]
