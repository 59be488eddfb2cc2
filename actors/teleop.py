"""Teleoperation: robosuite's keyboard and SpaceMouse devices as an actor policy.

A person drives the arm; the episode's operator time is its wall time. The device is read once
per control step (``Device.input2action``) and its action dictionary mapped to the env's flat
action vector the way robosuite's own teleop script does for one robot: the arm's ``delta`` (or
``abs``, for absolute controllers) entry and the gripper entry. A reset request from the device
(keyboard ``q``) ends the episode: the policy reports ``done`` and holds still.

The keyboard needs a display (pynput listens to X11 key events); the SpaceMouse needs ``hid``
and the device. Both raise a clear error when they cannot start.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

DEVICES = ("keyboard", "spacemouse")


class TeleopError(RuntimeError):
    """The teleop device cannot be opened here (no display, no device, missing library)."""


def open_device(
    name: str, env: Any, pos_sensitivity: float = 1.0, rot_sensitivity: float = 1.0
) -> Any:
    """Open robosuite's device ``name`` for ``env``; raises TeleopError with what to do."""
    try:
        if name == "keyboard":
            from robosuite.devices import Keyboard

            return Keyboard(
                env=env, pos_sensitivity=pos_sensitivity, rot_sensitivity=rot_sensitivity
            )
        if name == "spacemouse":
            from robosuite.devices import SpaceMouse

            return SpaceMouse(
                env=env, pos_sensitivity=pos_sensitivity, rot_sensitivity=rot_sensitivity
            )
    except Exception as exc:  # pynput without X, hid without a device...
        hint = (
            "run it on a machine with a display (DISPLAY set)"
            if name == "keyboard"
            else "plug in the SpaceMouse and install `hidapi`"
        )
        raise TeleopError(f"cannot open the {name} device: {exc}; {hint}") from exc
    raise TeleopError(f"unknown teleop device {name!r} (choose from {', '.join(DEVICES)})")


def device_action(env: Any, ac_dict: Mapping[str, np.ndarray], robot_index: int = 0) -> np.ndarray:
    """Map a device's ``input2action`` dictionary to the env's flat (Da,) action."""
    robot = env.robots[robot_index]
    action: dict[str, np.ndarray] = {}
    for arm in robot.arms:
        kind = getattr(robot.part_controllers[arm], "input_type", "delta")
        action[arm] = np.asarray(ac_dict[f"{arm}_abs" if kind == "absolute" else f"{arm}_delta"])
        action[f"{arm}_gripper"] = np.asarray(ac_dict[f"{arm}_gripper"])
    return np.asarray(robot.create_action_vector(action), dtype=np.float64)


class TeleopPolicy:
    """A person at a robosuite device, as a per-step policy (``autoil.core.Policy``)."""

    version = "teleop"

    def __init__(self, device: Any, env: Any):
        self.device = device
        self.env = env
        self.done = False
        self._hold = np.zeros(env.action_dim)

    def reset(self) -> None:
        self.device.start_control()
        self.done = False

    def predict_action(self, obs_history: list) -> np.ndarray:
        if self.done:
            return self._hold[None]
        ac_dict = self.device.input2action()
        if ac_dict is None:  # the person asked to end the episode
            self.done = True
            return self._hold[None]
        action = device_action(self.env, ac_dict)
        self._hold = action.copy()
        self._hold[:-1] = 0.0  # keep the gripper as it was, stop moving
        return action[None]
