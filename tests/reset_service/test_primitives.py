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
