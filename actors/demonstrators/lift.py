"""Lift: hover over the cube, descend, close, lift ~15 cm, hold. Re-grasps after a miss.

``LiftDemonstrator`` is also the grasping half of the pick-and-place demonstrators (``stack``,
``can``): they override ``OBJECT``, ``YAW_SYMMETRY`` and ``_after_lift``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from actors.demonstrators.base import CLOSED, OPEN, DemoConfig, WaypointDemonstrator, wrap, yaw_of


def grasp_yaw(
    object_quat: np.ndarray, eef_quat: np.ndarray, symmetry: float | None = np.pi / 2
) -> float:
    """Finger yaw (rad) aligned with a face of a box, the one closest to the current yaw.

    Works for a box lying on any face (uses a horizontal-most body axis). ``symmetry`` None
    (a cylinder): the current yaw.
    """
    cur = yaw_of(Rotation.from_quat(eef_quat))
    if symmetry is None:
        return cur
    axes = Rotation.from_quat(object_quat).as_matrix()
    side = axes[:, int(np.argmin(np.abs(axes[2])))]
    obj_yaw = float(np.arctan2(side[1], side[0]))
    return cur + wrap(obj_yaw - cur, symmetry)


class LiftDemonstrator(WaypointDemonstrator):
    """Scripted Lift operator; phases approach -> descend -> close -> lift -> hold."""

    OBJECT = "cube"
    """Privileged key prefix of the object to grasp."""
    YAW_SYMMETRY: float | None = np.pi / 2
    """Yaw symmetry of the object (rad); None: any yaw grasps it."""
    GRASP_DZ = (-0.004, 0.002)
    """Range of the grasp height relative to the object's centre, metres."""

    def __init__(self, config: DemoConfig):
        super().__init__(config)
        self._plan(self.rng)

    def _plan(self, rng: np.random.Generator) -> None:
        st = self.style
        self.hover_m = float(rng.uniform(0.06, 0.12))
        self.approach_off = np.append(rng.normal(0.0, 0.01 + st.overshoot_m, 2), 0.0)
        self.grasp_off = np.append(rng.normal(0.0, st.aim_m, 2), rng.uniform(*self.GRASP_DZ))
        self.yaw_err = float(rng.normal(0.0, st.aim_yaw_rad))
        self.lift_m = float(rng.uniform(0.12, 0.18))
        self.close_steps = int(rng.integers(6, 10))
        self.hold_steps = int(rng.integers(3, 8))
        self._yaw: float | None = None
        self._lift_z = 0.0
        self.attempts = 0
        self._advance("approach")

    def _step(self, p: dict[str, np.ndarray]) -> np.ndarray:
        obj = p[f"{self.OBJECT}_pos"]
        if self._yaw is None or self.phase == "approach":
            self._yaw = self._grasp_yaw(p) + self.yaw_err
        if self.phase == "approach":
            target = obj + self.approach_off + [0.0, 0.0, self.hover_m]
            action, err, yaw_err = self._goto(p, target, self._yaw, OPEN)
            if err < 0.02 and yaw_err < 0.1:
                self._advance("descend", precise=True)
            return action
        if self.phase == "descend":
            action, err, _ = self._goto(p, obj + self.grasp_off, self._yaw, OPEN, speed=0.6)
            if err < 0.008 or self.phase_steps > 40:
                self._advance("close", precise=True)
            return action
        if self.phase == "close":
            action, _, _ = self._goto(p, obj + self.grasp_off, self._yaw, CLOSED, speed=0.3)
            if self.phase_steps >= self.close_steps:
                self._lift_z = float(obj[2]) + self.lift_m
                self._advance("lift")
            return action
        if self.phase == "lift":
            target = np.array([p["eef_pos"][0], p["eef_pos"][1], self._lift_z])
            action, err, _ = self._goto(p, target, self._yaw, CLOSED, speed=0.7)
            if self._slipped(p) and self.attempts < 3:
                self.attempts += 1
                self._advance("approach")
            elif err < 0.015:
                self._advance("hold")
            return action
        return self._after_lift(p)

    def _grasp_yaw(self, p: dict[str, np.ndarray]) -> float:
        """Finger yaw (rad) for the grasp, before the operator's aiming error."""
        return grasp_yaw(p[f"{self.OBJECT}_quat"], p["eef_quat"], self.YAW_SYMMETRY)

    def _slipped(self, p: dict[str, np.ndarray]) -> bool:
        """The object is no longer between the fingers."""
        return bool(np.linalg.norm(p["eef_pos"] - p[f"{self.OBJECT}_pos"]) > 0.04)

    def _after_lift(self, p: dict[str, np.ndarray]) -> np.ndarray:
        """Lift: hold the cube up for a few steps, then done."""
        assert self._yaw is not None
        target = np.array([p["eef_pos"][0], p["eef_pos"][1], self._lift_z])
        action, _, _ = self._goto(p, target, self._yaw, CLOSED, speed=0.7)
        if self.phase_steps >= self.hold_steps:
            self.done = True
        return action
