"""Success rules of ``actors.runner.run_episode`` on a real robosuite Lift cell: the scripted
demonstrator lifts the cube, then the gripper opens and the cube falls back. ``any`` counts
that a success (and stops at the first success step); ``final`` does not."""

import numpy as np
import pytest

from actors.demonstrators import DemoConfig
from actors.policies import ScriptedPolicy
from actors.recorder import ChunkPipe, EpisodeRecorder
from actors.runner import EpisodeLimits, run_episode
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig, reference_horizon
from actors.sim.stages import parse_stages, stage_counts, stages_of
from autoil.commands.eval_cmd import NullSink


class LiftThenDrop:
    """The scripted Lift expert until the cell reports success, then gripper open, no motion."""

    def __init__(self, cell: RobosuiteCell):
        self.cell = cell
        self.expert = ScriptedPolicy("Lift", DemoConfig(quality=1.0, seed=0), cell.privileged)
        self.lifted = False

    def reset(self) -> None:
        self.expert.reset()
        self.lifted = False

    def predict_action(self, obs_history):
        self.lifted = self.lifted or self.cell.env_success()
        if not self.lifted:
            return self.expert.predict_action(obs_history)
        return np.array([[0, 0, 0, 0, 0, 0, -1.0]])


@pytest.fixture(scope="module")
def cell():
    c = RobosuiteCell(SimCellConfig(task="Lift", horizon=200, seed=0, hard_reset=False))
    yield c
    c.close()


def run(cell, rule: str, max_steps: int = 200):
    cell.reset(seed=3)
    pipe = ChunkPipe(NullSink())
    try:
        recorder = EpisodeRecorder(pipe)
        recorder.begin(f"rule-{rule}")
        # success_steps=0: ``final`` never stops early, so the drop happens inside the episode
        limits = EpisodeLimits(
            max_steps=max_steps, n_action_steps=1, success_steps=0, success_rule=rule
        )
        out = run_episode(cell, LiftThenDrop(cell), recorder, limits, record_state=False)
        recorder.abandon()
        return out
    finally:
        pipe.close()


def test_any_step_success_counts_a_success_that_is_lost_later(cell):
    anyr = run(cell, "any")
    assert anyr.env_success is True and anyr.success_step is not None
    assert anyr.n_steps == anyr.success_step  # stops at the first success
    horizon = anyr.success_step + 15  # the cube has fallen back by then
    final = run(cell, "final", horizon)
    assert final.success_step == anyr.success_step  # the same rollout up to there
    assert final.n_steps == horizon and final.env_success is False
    # staged success (actors.sim.stages): grasped before lifted, lifted at the success step --
    # and still reached in the "final" rollout whose cube fell back
    for out in (anyr, final):
        st = parse_stages(out.stages)
        assert list(st) == ["grasped", "lifted"] and st["grasped"] < st["lifted"]
        assert st["lifted"] == anyr.success_step


def test_stages_not_reached_are_absent(cell):
    cell.reset(seed=3)
    pipe = ChunkPipe(NullSink())
    try:
        recorder = EpisodeRecorder(pipe)
        recorder.begin("still")

        class Still:  # never moves: nothing grasped, nothing lifted
            def reset(self) -> None: ...

            def predict_action(self, obs_history):
                return np.zeros((1, 7))

        out = run_episode(
            cell,
            Still(),
            recorder,
            EpisodeLimits(max_steps=5, n_action_steps=1),
            record_state=False,
        )
        recorder.abandon()
    finally:
        pipe.close()
    assert out.stages == "" and out.env_success is False
    assert stage_counts([out.stages, "grasped=3", "grasped=2,lifted=9"], stages_of("Lift")) == {
        "grasped": 2,
        "lifted": 1,
    }
    with pytest.raises(ValueError, match="name=step"):
        parse_stages("grasped")


def test_rules_and_reference_horizons_are_checked():
    with pytest.raises(ValueError, match="success_rule"):
        EpisodeLimits(max_steps=10, success_rule="last3")
    assert reference_horizon("Lift") == 400 and reference_horizon("NutAssemblySquare") == 400
    with pytest.raises(ValueError, match="no reference evaluation horizon"):
        reference_horizon("Door")


@pytest.mark.parametrize("task", ["Stack", "NutAssemblySquare", "PickPlaceCan"])
def test_no_stage_holds_at_rest(task):
    c = RobosuiteCell(SimCellConfig(task=task, seed=0, hard_reset=False))
    try:
        c.reset(seed=0)
        flags = c.stages()
        assert list(flags) == list(stages_of(task)) and not any(flags.values()), flags
    finally:
        c.close()
