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


def test_a_reset_plans_demonstration_follows_its_state_not_the_cells_history(tmp_path):
    """Two cells of a recipe take a stage's reset plans in arrival order; a scripted operator's
    style is drawn from the plan's seed, so the same initial state gets the same demonstration
    whichever cell, and whichever turn, it reaches (two grids had drawn the same seeds and
    different demonstrations before)."""
    from actors.collect import Collector, CollectorIdentity
    from actors.policies import ScriptedPolicy
    from actors.recorder import ChunkPipe, EpisodeRecorder
    from actors.runner import EpisodeLimits
    from actors.sim.wire import to_wire
    from actors.sinks import DirectorySink
    from episodes.format import read_episode

    cell = RobosuiteCell(SimCellConfig(task="Lift", horizon=30, hard_reset=False))
    try:
        states = {}
        for s in (7, 8):
            cell.reset(seed=s)
            states[s] = to_wire(cell.capture_initial_state())
        actions = {}
        for name, cell_seed, order in (("a", 0, (7, 8)), ("b", 99, (8, 7))):
            out = tmp_path / name
            pipe = ChunkPipe(DirectorySink(out))
            policy = ScriptedPolicy(
                "Lift",
                DemoConfig(quality=0.5, seed=cell_seed, control_hz=cell.control_hz),
                cell.privileged,
            )
            col = Collector(
                cell,
                policy,
                EpisodeRecorder(pipe, 50),
                CollectorIdentity(cell=f"cell-{name}", source="human"),
                EpisodeLimits(max_steps=30, n_action_steps=1, n_obs_steps=1),
            )
            for s in order:
                col.run_one(initial_state=states[s])
            pipe.flush()
            pipe.close()
            for path in out.glob("*.mcap"):
                ep = read_episode(path)
                actions[(name, ep.initial_state.seed)] = ep.steps.actions
        for s in (7, 8):
            np.testing.assert_array_equal(actions[("a", s)], actions[("b", s)], err_msg=f"seed {s}")
        assert not np.array_equal(actions[("a", 7)][:20], actions[("a", 8)][:20])
    finally:
        cell.close()
