"""Teleop: a synthetic robosuite device drives a real Lift cell through TeleopPolicy."""

from __future__ import annotations

import os

import numpy as np
import pytest

from actors.sim.quiet import import_robosuite
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.teleop import TeleopError, TeleopPolicy, device_action, open_device

import_robosuite()
# robosuite.devices imports its keyboard device, whose pynput needs an X server; tests have none.
os.environ.setdefault("PYNPUT_BACKEND", "dummy")
from robosuite.devices import Device  # noqa: E402


class ScriptedDevice(Device):
    """A device whose 'person' pushes +x with the gripper closed, then asks for a reset."""

    def __init__(self, env, steps_before_reset: int = 1000):
        super().__init__(env)
        self.steps_before_reset = steps_before_reset
        self.n = 0

    def start_control(self) -> None:
        self._reset_internal_state()
        self.n = 0

    def get_controller_state(self) -> dict:
        self.n += 1
        return {
            "dpos": np.array([0.01, 0.0, 0.0]),
            "rotation": np.eye(3),
            "raw_drotation": np.zeros(3),
            "grasp": 1,
            "reset": int(self.n > self.steps_before_reset),
            "base_mode": 0,
        }

    def _postprocess_device_outputs(self, dpos, drotation):
        return np.clip(dpos * 50, -1, 1), np.clip(drotation, -1, 1)


@pytest.fixture(scope="module")
def cell():
    c = RobosuiteCell(SimCellConfig(task="Lift", seed=3))
    yield c
    c.close()


def test_device_to_action_mapping(cell: RobosuiteCell) -> None:
    cell.reset(seed=3)
    dev = ScriptedDevice(cell.env)
    dev.start_control()
    action = device_action(cell.env, dev.input2action())
    assert action.shape == (cell.action_dim,)
    assert action[0] == pytest.approx(0.5)  # dpos 0.01 x 50 -> +x half speed
    assert np.allclose(action[1:6], 0.0)
    assert action[6] == 1.0  # grasp -> gripper closed


def test_teleop_policy_moves_the_arm_and_ends_on_reset(cell: RobosuiteCell) -> None:
    cell.reset(seed=3)
    x0 = cell.get_obs()["robot0_eef_pos"][0]
    policy = TeleopPolicy(ScriptedDevice(cell.env, steps_before_reset=10), cell.env)
    policy.reset()
    for _ in range(10):
        cell.exec_actions(policy.predict_action([cell.get_obs()]), np.zeros(1, np.int64))
    assert cell.get_obs()["robot0_eef_pos"][0] > x0 + 0.05  # moved forward
    assert not policy.done
    hold = policy.predict_action([cell.get_obs()])  # the 11th read asks for a reset
    assert policy.done
    assert np.allclose(hold[0, :6], 0.0) and hold[0, 6] == 1.0  # stop, keep the grasp


def test_unknown_device_is_a_clear_error(cell: RobosuiteCell) -> None:
    with pytest.raises(TeleopError, match="unknown teleop device"):
        open_device("joystick", cell.env)
