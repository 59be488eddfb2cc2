"""End to end on loopback: a store, ``autoil reset``, two sim actors following resets with 5%
injected reset failures, tags from the committed events, an operator who resolves requests."""

from __future__ import annotations

import numpy as np
import pytest

from episodes.format import read_episode
from tests.conftest import Procs
from tests.reset_service.fleet import run_fleet

PER_CELL = 5
HORIZON = 60  # steps: the failed episodes (targeted by explicit resets) need not run Lift's 200


# ~75 CPU-s; make test keeps the reset service end to end in the recipe and kill tests
@pytest.mark.long
def test_two_cells_follow_resets(procs: Procs, tmp_path) -> None:
    # actor seeds 0 and 11 make the seeded 5% injection fail cell-0's plans 3 and 4 (escalated
    # with max_retries=1) and cell-1's plan 4 (retried): both paths run deterministically.
    seen, acct, root = run_fleet(
        procs,
        tmp_path,
        episodes_per_cell=PER_CELL,
        fail_prob=0.05,
        extra_set=("reset.max_retries=1",),
        timeout_s=300,
        horizon=HORIZON,
    )
    episodes = [read_episode(p) for p in sorted(root.rglob("*.mcap"))]
    assert len(episodes) == 2 * PER_CELL
    plans = {p.plan_id: (t, p) for t, p in seen.plans}
    results = {r.plan_id: (t, r) for t, r in seen.results}
    total = acct["total"]

    # every failure was retried or escalated, and every escalation resolved
    for pid, (_t, r) in results.items():
        if not (r.ok and r.verified):
            plan = plans[pid][1]
            later = [
                p
                for _, p in plans.values()
                if p.cell == plan.cell
                and p.after_episode_id == plan.after_episode_id
                and p.attempt == plan.attempt + 1
            ]
            operator = [q for q in seen.requests if q.cell == plan.cell]
            assert later or operator, f"failure of {pid} neither retried nor escalated"
    assert seen.requests and sorted(q.request_id for q in seen.requests) == sorted(seen.resolved)
    assert any(p.primitive == "operator" for _, p in plans.values())
    assert total["operator_requests"] == total["operator_resolutions"] == len(seen.requests)
    assert total["retries"] >= 1 and total["violations"] == 0
    n_failed = sum(not (r.ok and r.verified) for _, r in results.values())
    assert total["failures"] == n_failed and total["episodes"] == 2 * PER_CELL
    assert total["resets"] == sum(r.ok and r.verified for _, r in results.values())

    # the physical primitives really ran: failures were followed by a pick-and-place that put the
    # cube down within tolerance of the planned position before the exact restore
    picks = [r for _, r in results.values() if r.details.get("skill") == "pick_and_place"]
    assert picks and all(float(r.details["place_error_m"]) <= 0.02 for r in picks if r.ok)

    explicit = 0
    for ep in episodes:
        meta, init = ep.meta, ep.initial_state
        t_plan, plan = plans[meta.extra["reset_plan"]]
        t_res, res = results[plan.plan_id]
        assert plan.cell == meta.cell and plan.target_id == meta.extra["reset_target"]
        assert res.ok and res.verified and res.t_unix_ns <= meta.started_unix_ns
        # no plan for this cell was sent while the episode ran
        assert not [
            p
            for t, p in seen.plans
            if p.cell == meta.cell and meta.started_unix_ns < t < meta.ended_unix_ns
        ]
        if plan.target is not None:  # an explicit state: reached bit-exactly
            explicit += 1
            assert np.array_equal(init.flat_state, plan.target.flat_state)
            assert init.model_xml == plan.target.model_xml
        else:
            assert init.seed == int(plan.params["seed"])
    # exactly one reset per episode: each episode's reset plan is used by that episode only
    used = [ep.meta.extra["reset_plan"] for ep in episodes]
    assert len(set(used)) == len(used)
    assert explicit >= 1, "no explicit (failed-episode) state was targeted"
