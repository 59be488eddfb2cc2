"""Pick-and-place on top of ``LiftDemonstrator``, and the Stack task (cubeA onto cubeB).

After the lift: carry the object at a safe height until its centre is over the place point,
lower it, open, retreat. Targets are closed-loop on the object's own position, so an object that
shifted in the fingers still lands where it should.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from actors.demonstrators.base import CLOSED, OPEN, yaw_of
from actors.demonstrators.lift import LiftDemonstrator


class PickPlaceDemonstrator(LiftDemonstrator):
    """Grasp ``OBJECT`` (Lift's phases), then carry -> lower -> open -> retreat.

    Subclasses give ``_place(p) -> (3,)``: where the object's centre should be at release, m.
    """

    CARRY_ABOVE_M = 0.06
    """Carry height of the object's centre above its release point, metres."""

    def _place(self, p: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def _after_lift(self, p: dict[str, np.ndarray]) -> np.ndarray:
        assert self._yaw is not None
        eef, obj = p["eef_pos"], p[f"{self.OBJECT}_pos"]
        place = self._place(p) + np.append(self.grasp_off[:2] * 0.5, 0.0)
        shift = place - obj
        if self.phase == "hold":
            self._advance("carry")
        if self.phase in ("carry", "lower") and self._slipped(p) and self.attempts < 3:
            self.attempts += 1
            self._advance("approach")
            return self._goto(p, eef + [0, 0, 0.03], self._yaw, OPEN)[0]
        if self.phase == "carry":
            target = eef + shift
            target[2] = eef[2] + (place[2] + self.CARRY_ABOVE_M - obj[2])
            action, _, _ = self._goto(p, target, self._yaw, CLOSED, speed=0.8)
            if np.linalg.norm(shift[:2]) < 0.008:
                self._advance("lower", precise=True)
            return action
        if self.phase == "lower":
            action, _, _ = self._goto(p, eef + shift, self._yaw, CLOSED, speed=0.4)
            if shift[2] > -0.006 or self.phase_steps > 50:
                self._advance("open")
            return action
        if self.phase == "open":
            action, _, _ = self._goto(p, eef, self._yaw, OPEN, speed=0.1)
            if self.phase_steps >= self.close_steps:
                self._lift_z = float(eef[2]) + self.lift_m * 0.6
                self._advance("retreat")
            return action
        target = np.array([eef[0], eef[1], self._lift_z])
        action, err, _ = self._goto(p, target, self._yaw, OPEN, speed=0.6)
        if err < 0.02:
            self.done = True
        return action


class StackDemonstrator(PickPlaceDemonstrator):
    """Stack: put cubeA (4 cm) on cubeB (5 cm), release, retreat."""

    OBJECT = "cubeA"
    NEAR_M = 0.12
    """cubeB closer than this (m, centre to centre) decides the grasp yaw."""

    def _grasp_yaw(self, p: dict[str, np.ndarray]) -> float:
        """Of the face-aligned yaws, close the fingers across the line to cubeB when it is near,
        so that no finger lands on it."""
        yaw = super()._grasp_yaw(p)
        to_b = (p["cubeB_pos"] - p["cubeA_pos"])[:2]
        if np.linalg.norm(to_b) > self.NEAR_M:
            return yaw
        away = float(np.arctan2(to_b[1], to_b[0]))
        cur = yaw_of(Rotation.from_quat(p["eef_quat"]))
        other = yaw - np.pi / 2 if yaw > cur else yaw + np.pi / 2  # <= 90 deg of wrist turn
        return max((yaw, other), key=lambda y: abs(np.sin(y - away)))

    def _place(self, p: dict[str, np.ndarray]) -> np.ndarray:
        top = p["cubeB_pos"][2] + p["cubeB_size"][2] + p["cubeA_size"][2] + 0.004
        return np.array([p["cubeB_pos"][0], p["cubeB_pos"][1], top])
