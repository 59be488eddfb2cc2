"""A cell's action space: the arm controller's input type, as the reference's robomimic settings.

* ``delta`` (robosuite's default): (7,) in [-1, 1]: delta position (x 0.05 m per step), delta
  axis-angle (x 0.5 rad per step), gripper; the controller clips and scales.
* ``absolute``: OSC_POSE with ``input_type = "absolute"``: (7,) target position (m) and target
  orientation as an axis-angle vector (rad), both in the robot base frame, then the gripper in
  [-1, 1]. Diffusion Policy's strongest robomimic results use these targets (its ``abs_action``
  datasets), with the rotation learned as 6-D (``policies.action_repr``).

Episodes record the space they were collected in (``action_space`` of the cell config in
``EpisodeMeta.extra["cell_config"]``, read by ``episodes.meta_record.episode_action_space``), a
policy's ``PolicySpec.action_space`` says which it produces (one training set holds one space),
and a cell loads only a policy of its own space (``policies.checkpoint.check_spec``).

Scripted demonstrators think in deltas. In an absolute cell, :func:`delta_to_absolute` turns each
delta into the target the delta controller would have set from the current state, with the
controller's own arithmetic (input clipping, scaling, the rotation applied to the achieved
orientation) — the reference's conversion of robomimic's delta datasets, done online: the same
demonstration in either space moves the robot the same way (tests/actors/test_action_space.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bus.messages.policy import check_action_space


def configure(arm_part: dict[str, Any], space: str, controller: str) -> None:
    """Set the input type of one arm part's controller config (in place) for ``space``."""
    check_action_space(space)
    if space == "absolute":
        if controller != "OSC_POSE":
            raise ValueError(
                f"the absolute action space needs the OSC_POSE controller, the "
                f"cell has {controller}"
            )
        arm_part["input_type"] = "absolute"
        arm_part["input_ref_frame"] = "base"


def _arm(env: Any) -> Any:
    robot = env.robots[0]
    if len(env.robots) != 1 or len(robot.arms) != 1:
        raise ValueError("the absolute action space supports one robot with one arm")
    part = robot.part_controllers[robot.arms[0]]
    if getattr(part, "control_dim", None) != 6 or not getattr(part, "use_ori", False):
        raise ValueError("the absolute action space needs an OSC_POSE arm (6 controlled dims)")
    return robot, part


def delta_to_absolute(env: Any, action: np.ndarray) -> np.ndarray:
    """The absolute action (target position, target axis-angle, then the rest unchanged) that
    moves an absolute-input arm exactly as the delta ``action`` (7,) would move a delta-input
    one from the current state. The controller's goal is left at that target (the next
    ``env.step`` sets the same goal again)."""
    robot, part = _arm(env)
    if part.input_type != "absolute":
        raise ValueError("delta_to_absolute on a cell whose controller takes delta actions")
    delta = np.asarray(action, dtype=np.float64)
    robot.composite_controller.update_state()  # the base frame, as robot.control does first
    # the pose the controller reads: env.step computes it (mj_step1) before its first control
    # call, while after the last step the poses lag the state by one substep (lite physics)
    part.update(force=True)
    part.input_type = "delta"
    try:
        part.set_goal(delta[:6])  # robosuite's own clipping, scaling and goal arithmetic
        pos, ori = np.array(part.goal_pos, dtype=np.float64), np.array(part.goal_ori)
    finally:
        part.input_type = "absolute"
    out = delta.copy()
    out[:3] = pos
    out[3:6] = Rotation.from_matrix(ori).as_rotvec()
    return out
