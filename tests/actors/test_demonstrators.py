"""Scripted demonstrators on the real robosuite: success, variability, replayable rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from actors.demonstrators import DemoConfig, Demonstrator, make_demonstrator, run_demo_episode
from actors.demonstrators.square import plan_turn
from actors.sim.replay import max_deviation, replay_in_cell
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig


@pytest.fixture(scope="module")
def lift_cell():
    cell = RobosuiteCell(SimCellConfig(task="Lift", hard_reset=False))
    yield cell
    cell.close()


def _run(cell, task: str, seed: int, quality: float = 0.9):
    demo = make_demonstrator(task, DemoConfig(quality=quality))
    return demo, run_demo_episode(cell, demo, np.random.default_rng(seed), seed=seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lift_succeeds(lift_cell, seed):
    demo, r = _run(lift_cell, "Lift", seed)
    assert isinstance(demo, Demonstrator)
    assert r.success and demo.done
    assert r.n_steps == len(r.actions) == len(r.states) == len(r.obs) < lift_cell.horizon
    assert r.actions.shape == (r.n_steps, 7) and np.all(np.abs(r.actions) <= 1.0)
    assert r.operator_seconds >= r.n_steps / 20.0
    np.testing.assert_array_equal(r.states[0], r.initial_state.flat_state)


@pytest.mark.long  # a second robot model to compile (~14 CPU-s); make test keeps Lift and Stack
def test_square_succeeds_and_replays():
    cell = RobosuiteCell(SimCellConfig(task="NutAssemblySquare", hard_reset=False))
    try:
        _, r = _run(cell, "NutAssemblySquare", 0)
        assert r.success
        replayed = replay_in_cell(cell, r.initial_state, r.actions)
        assert max_deviation(replayed, r.states) == 0.0
        assert cell.env_success()  # the replayed episode ends in success too
    finally:
        cell.close()


def test_seeds_vary_and_repeat(lift_cell):
    _, a = _run(lift_cell, "Lift", 7)
    _, b = _run(lift_cell, "Lift", 7)
    _, c = _run(lift_cell, "Lift", 8)
    np.testing.assert_array_equal(a.actions, b.actions)
    n = min(a.n_steps, c.n_steps)
    assert a.n_steps != c.n_steps or np.abs(a.actions[:n] - c.actions[:n]).max() > 0.05


def test_lower_quality_is_slower(lift_cell):
    crisp = _run(lift_cell, "Lift", 3, quality=1.0)[1].operator_seconds
    sloppy = _run(lift_cell, "Lift", 3, quality=0.4)[1].operator_seconds
    assert sloppy > crisp, (sloppy, crisp)  # same seed, same start: only the style differs


def test_plan_turn_never_points_handle_away():
    for nut_yaw in np.linspace(-np.pi, np.pi, 73):
        grasp, turn = plan_turn(float(nut_yaw), np.pi / 2)
        final = np.arctan2(np.sin(nut_yaw + turn), np.cos(nut_yaw + turn))
        assert abs(final) > np.pi / 4  # +x is away from the robot
        side = np.arctan2(np.sin(grasp - nut_yaw), np.cos(grasp - nut_yaw))
        assert abs(abs(side) - np.pi / 2) < 1e-9  # fingers close across the handle


def test_unknown_task():
    with pytest.raises(KeyError):
        make_demonstrator("Door", DemoConfig())


@pytest.mark.parametrize("task", ["Stack", pytest.param("PickPlaceCan", marks=pytest.mark.long)])
def test_pick_place_tasks_succeed(task):
    cell = RobosuiteCell(SimCellConfig(task=task, hard_reset=False))
    try:
        demo, r = _run(cell, task, 1)
        assert r.success and demo.done
    finally:
        cell.close()
