"""Reset primitives on a real robosuite Lift cell, in process: the physical skills, the exact
restore, verification against the distribution's own ranges, and the rho'_0 variant."""

from __future__ import annotations

import numpy as np
import pytest

from actors.reset_exec import ResetExecConfig, ResetExecutor
from actors.sim import reset_skills as skills
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.sim.wire import to_wire
from bus import messages as m


@pytest.fixture(scope="module")
def cell():
    c = RobosuiteCell(SimCellConfig(task="Lift"))
    yield c
    c.close()


@pytest.fixture
def ex(cell):
    e = ResetExecutor(cell, "cell-0", ResetExecConfig(seed=3))
    yield e
    e.close()


def _mess_up(cell: RobosuiteCell, seed: int) -> None:
    """A random "episode": the arm and cube end up somewhere else."""
    cell.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        cell.env.step(rng.uniform(-1, 1, cell.action_dim))


def _plan(primitive: str, seed: int, **params: str) -> m.ResetPlan:
    return m.ResetPlan(
        plan_id=f"p-{primitive}-{seed}",
        cell="cell-0",
        primitive=primitive,
        target_id=f"seed-{seed}",
        timeout_s=30.0,
        params={"seed": str(seed), **params},
    )


def test_pick_and_place_puts_the_cube_at_the_planned_pose_then_restores_exactly(cell, ex) -> None:
    _mess_up(cell, 1)
    out = ex.run(_plan("pick_and_place", 4242))
    r = out.result
    assert r.ok and r.verified, r.reason
    assert r.details["skill"] == "pick_and_place" and r.details["object"] == "cube"
    assert float(r.details["place_error_m"]) <= 0.02 and int(r.details["steps"]) > 20
    # the reached state is exactly the seeded draw of the env's own distribution
    fresh = RobosuiteCell(SimCellConfig(task="Lift"))
    try:
        fresh.reset(seed=4242)
        want = to_wire(fresh.capture_initial_state())
    finally:
        fresh.close()
    assert np.array_equal(out.state.flat_state, want.flat_state) and out.state.seed == 4242
    goal = np.array([float(v) for v in r.details["target_xy"].split(",")])
    assert np.allclose(cell.privileged()["cube_pos"][:2], goal, atol=1e-4)


def test_out_of_reach_fails_pick_and_place_and_retrieve_pulls_it_back(cell, ex) -> None:
    _mess_up(cell, 2)
    skills.pull_back(cell.env, "cube", np.array([0.0, 0.9, 0.82]))  # off the table
    r = ex.run(_plan("pick_and_place", 7)).result
    assert not r.ok and "out of reach" in r.reason
    out = ex.run(_plan("retrieve", 7))
    assert out.result.ok and out.result.verified, out.result.reason
    assert out.result.details["retrieved"] == "1"
    assert float(out.result.details["place_error_m"]) <= 0.02


def test_replay_trajectory_plays_a_recorded_file(cell, tmp_path) -> None:
    traj = np.zeros((12, cell.action_dim))
    traj[:, 2], traj[:, -1] = 0.4, -1.0
    np.save(tmp_path / "off_hook.npy", traj)
    e = ResetExecutor(
        cell, "cell-0", ResetExecConfig(trajectories={"Lift": str(tmp_path / "off_hook.npy")})
    )
    _mess_up(cell, 3)
    out = e.run(_plan("replay_trajectory", 11))
    assert out.result.ok and out.result.verified and out.result.details["skill"] == "trajectory"
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    with pytest.raises(ValueError, match="need"):
        ResetExecutor(
            cell, "cell-0", ResetExecConfig(trajectories={"Lift": str(tmp_path / "bad.npy")})
        )


def test_verification_checks_the_distribution_ranges(cell, ex) -> None:
    out = ex.run(_plan("restore_state", 5))
    assert out.result.verified and ex.in_distribution() == ""
    box = skills.placement_bounds(cell.env)["cube"]
    assert np.allclose(box.lo, [-0.03, -0.03]) and np.allclose(box.hi, [0.03, 0.03])
    skills.pull_back(cell.env, "cube", np.array([0.12, 0.0, 0.83]))  # on the table, out of range
    assert "outside its initial-state range" in ex.in_distribution()


def test_variant_expands_the_placement_range(cell, ex) -> None:
    scale, outside = 2.0, 0
    for seed in range(20, 26):
        out = ex.run(_plan("restore_state", seed, variant="object_xy_scale", scale="2"))
        assert out.result.ok and out.result.verified, out.result.reason
        xy = cell.privileged()["cube_pos"][:2]
        assert np.all(np.abs(xy) <= 0.03 * scale + 0.01)
        outside += bool(ex.in_distribution(1.0))  # rho_0's own range is narrower
        # reproducible from (seed, scale): the same plan reaches the same state
        again = ex.run(_plan("restore_state", seed, variant="object_xy_scale", scale="2"))
        assert np.array_equal(again.state.flat_state, out.state.flat_state)
    assert outside >= 2, "the variant never left rho_0's range"
    # the motion primitives reach variant targets too
    _mess_up(cell, 4)
    out = ex.run(_plan("pick_and_place", 21, variant="object_xy_scale", scale="2"))
    assert out.result.ok and out.result.verified, out.result.reason


def test_a_near_failure_start_is_a_new_attempt_not_a_replay(cell, ex) -> None:
    """Issue 40: restoring a failed start exactly carries the failure's own seed (which reseeds
    the policy's noise: the same checkpoint replays the failure bit for bit); a near plan is a
    fresh rho_0 draw of its own seed (robot start, noise) with each object within the radius of
    its failed pose — verified, never the failed state, and different for each seed."""
    _mess_up(cell, 5)
    cell.reset(seed=5)
    failed = to_wire(cell.capture_initial_state())
    failed_cube = np.array(cell.privileged()["cube_pos"])
    exact = ex.run(
        m.ResetPlan(
            plan_id="p-exact",
            cell="cell-0",
            primitive="restore_state",
            target_id="ep-f",
            target=failed,
            timeout_s=30.0,
        )
    )
    assert exact.result.verified and exact.state.seed == 5  # the replay: the failure's seed
    starts = []
    for seed in (1_000_123, 1_000_124):
        plan = m.ResetPlan(
            plan_id=f"p-near-{seed}",
            cell="cell-0",
            primitive="restore_state",
            target_id=f"ep-f-near-{seed}",
            target=failed,
            timeout_s=30.0,
            params={"seed": str(seed), "near_radius": "0.02", "near_of": "ep-f"},
        )
        out = ex.run(plan)
        assert out.result.verified, out.result.reason
        assert out.state.seed == seed  # fresh noise for the rollout
        assert not np.array_equal(out.state.flat_state, failed.flat_state)
        cube = np.array(cell.privileged()["cube_pos"])
        assert 0 < np.linalg.norm(cube[:2] - failed_cube[:2]) <= 0.02 + 0.01, cube
        robot = cell.env.robots[0]
        arm = np.array(cell.env.sim.data.qpos[robot._ref_joint_pos_indexes])
        cell.reset(seed=seed)  # the robot's start is rho_0's draw of that seed
        np.testing.assert_allclose(
            arm, cell.env.sim.data.qpos[robot._ref_joint_pos_indexes], atol=2e-3
        )
        starts.append(cube)
    assert not np.allclose(starts[0], starts[1])


def test_the_reset_service_draws_near_its_explicit_states_with_fresh_seeds() -> None:
    from reset_service.distributions import TaskDistribution

    cell = RobosuiteCell(SimCellConfig(task="Lift"))
    try:
        cell.reset(seed=9)
        state = to_wire(cell.capture_initial_state())
    finally:
        cell.close()
    d = TaskDistribution("Lift", seed=0, seed0=2_000_000, explicit_fraction=1.0, near_radius=0.03)
    d.explicit.add("ep-x", state)
    draws = [d.draw() for _ in range(3)]
    assert [t.params["near_of"] for t in draws] == ["ep-x"] * 3
    assert len({t.params["seed"] for t in draws}) == 3 and all(t.state is state for t in draws)
    assert [t.target_id for t in draws] == [f"ep-x-near-{2_000_000 + i}" for i in range(3)]
    exact = TaskDistribution("Lift", seed=0, seed0=2_000_000, explicit_fraction=1.0)
    exact.explicit.add("ep-x", state)
    assert exact.draw().target_id == "ep-x" and "near_radius" not in exact.draw().params
