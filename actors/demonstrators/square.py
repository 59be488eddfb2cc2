"""NutAssemblySquare: grasp the square nut's handle, carry it over the square peg, lower, release,
retreat.

STACK.md hints followed: the handle is grasped somewhat further out than its site (fewer
collisions of the fingers with the nut body); the nut is turned so that its square hole lines up
with the peg, choosing the turn whose handle never points away from the robot (+x, beyond the
arm's reach); success needs the gripper released and ~4 cm away, hence the retreat.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from actors.demonstrators.base import CLOSED, OPEN, DemoConfig, WaypointDemonstrator, wrap, yaw_of

_HANDLE_YAWS = ((np.pi, 0.0), (-np.pi / 2, 0.6), (np.pi / 2, 1.6))
"""(final handle direction rad, extra cost rad): towards the robot is preferred; -y (towards the
robot's centre line) next; +y (beyond peg1, near the reach limit) last; +x never."""
_NUT_HALF_H = 0.01
"""Half thickness of the square nut, metres."""


_WRIST_RANGE = (-1.8, 3.4)
"""Feasible wrist yaw offsets (rad) from the episode's start yaw for the Panda's default pose:
joint 7 reaches its limit after ~-1.9 rad of yaw one way and ~+4 rad the other (measured)."""


def plan_turn(nut_yaw: float, eef_yaw: float, wrist_offset: float = 0.0) -> tuple[float, float]:
    """(grasp finger yaw, nut turn) for a nut whose handle points along ``nut_yaw`` (rad).

    The turn brings the handle to an allowed direction (``_HANDLE_YAWS``); the fingers close
    across the handle. Among the (direction, finger side, wrap) choices whose wrist yaw stays in
    ``_WRIST_RANGE`` both at the grasp and after the turn (``wrist_offset`` = current yaw minus the
    episode's start yaw), take the least total rotation plus the direction's extra cost.
    """
    best: tuple[float, float, float] | None = None
    lo, hi = _WRIST_RANGE
    for target, extra in _HANDLE_YAWS:
        turn = wrap(target - nut_yaw)
        for side in (np.pi / 2, -np.pi / 2):
            for k in (-1, 0, 1):
                rel = wrap(nut_yaw + side - eef_yaw) + 2 * np.pi * k
                ends = (wrist_offset + rel, wrist_offset + rel + turn)
                penalty = 0.0 if all(lo <= e <= hi for e in ends) else 10.0
                cost = abs(rel) + abs(turn) + extra + penalty
                if best is None or cost < best[0]:
                    best = (cost, eef_yaw + rel, turn)
    assert best is not None
    return best[1], best[2]


class SquareDemonstrator(WaypointDemonstrator):
    """Square-nut operator: approach, descend, close, lift, carry + turn, lower, open, retreat."""

    def __init__(self, config: DemoConfig):
        super().__init__(config)
        self._plan(self.rng)

    def _plan(self, rng: np.random.Generator) -> None:
        st = self.style
        self.grasp_r = float(rng.uniform(0.060, 0.066) + rng.normal(0.0, 0.3 * st.aim_m))
        self.grasp_side = float(rng.normal(0.0, 0.3 * st.aim_m))
        self.grasp_dz = float(rng.uniform(-0.002, 0.004))
        self.hover_m = float(rng.uniform(0.05, 0.10))
        self.carry_dz = float(rng.uniform(0.155, 0.18))  # nut clears the peg top by >= 1.5 cm
        self.place_err = rng.normal(0.0, 0.15 * st.aim_m, 2)
        self.yaw_err = float(rng.normal(0.0, st.aim_yaw_rad))
        self.close_steps = int(rng.integers(6, 10))
        self.open_steps = int(rng.integers(4, 8))
        self.retreat_m = float(rng.uniform(0.08, 0.12))
        self._yaw = self._turn = self._table_z = self._retreat_z = self._handle_goal = 0.0
        self.attempts = 0
        self._grasp_plan: tuple[float, float, float] | None = None
        self._prev_eef: np.ndarray | None = None
        self._start_yaw: float | None = None
        self._advance("approach")

    def _step(self, p: dict[str, np.ndarray]) -> np.ndarray:
        center, handle = p["SquareNut_center_pos"], p["SquareNut_handle_pos"]
        u = (handle - center)[:2] / max(np.linalg.norm((handle - center)[:2]), 1e-9)
        nut_yaw = float(np.arctan2(u[1], u[0]))
        if self.phase in ("approach", "descend"):
            eef_yaw = yaw_of(Rotation.from_quat(p["eef_quat"]))
            if self._start_yaw is None:
                self._start_yaw = eef_yaw
            if self._grasp_plan is None:  # once per attempt: re-planning while turning flips sides
                offset = wrap(eef_yaw - self._start_yaw)
                self._grasp_plan = (*plan_turn(nut_yaw, eef_yaw, offset), nut_yaw)
            planned, self._turn, yaw0 = self._grasp_plan
            self._yaw = planned + wrap(nut_yaw - yaw0) + self.yaw_err
            side = np.array([-u[1], u[0]]) * self.grasp_side
            grasp = np.append(center[:2] + u * self.grasp_r + side, center[2] + self.grasp_dz)
            return self._approach(p, grasp)
        if self.phase == "close":
            action, _, _ = self._goto(p, p["eef_pos"], self._yaw, CLOSED, speed=0.2)
            if self.phase_steps >= self.close_steps:
                self._table_z = float(center[2])
                self._handle_goal = nut_yaw + self._turn
                self._advance("lift")
            return action
        if self.phase in ("lift", "carry", "lower") and self._dropped(p, handle):
            return self._goto(p, p["eef_pos"] + [0, 0, 0.05], self._yaw, OPEN)[0]
        return self._transport(p, center)

    def _approach(self, p: dict[str, np.ndarray], grasp: np.ndarray) -> np.ndarray:
        if self.phase == "approach":
            hover = grasp + [0, 0, self.hover_m]
            action, err, yaw_err = self._goto(p, hover, self._yaw, OPEN, rot_speed=0.6)
            if err < 0.015 and yaw_err < 0.08:
                self._advance("descend", precise=True)
            return action
        action, err, _ = self._goto(p, grasp, self._yaw, OPEN, speed=0.5)
        if err < 0.006 or self.phase_steps > 40:
            self._advance("close", precise=True)
        return action

    def _dropped(self, p: dict[str, np.ndarray], handle: np.ndarray) -> bool:
        """True (and back to approach) when the nut has left the fingers."""
        if np.linalg.norm(p["eef_pos"] - handle) < 0.04 or self.attempts >= 3:
            return False
        self.attempts += 1
        self._grasp_plan = None
        self._advance("approach")
        return True

    def _transport(self, p: dict[str, np.ndarray], center: np.ndarray) -> np.ndarray:
        eef, peg = p["eef_pos"], p["peg1_pos"]
        carry_z = self._table_z + self.carry_dz
        # closed loop on the nut's own yaw: a nut that pivots in the fingers still ends aligned
        nut_u = (p["SquareNut_handle_pos"] - center)[:2]
        remaining = wrap(self._handle_goal - float(np.arctan2(nut_u[1], nut_u[0])))
        final_yaw = yaw_of(Rotation.from_quat(p["eef_quat"])) + remaining
        if self.phase == "lift":
            action, err, _ = self._goto(p, [eef[0], eef[1], carry_z], self._yaw, CLOSED, speed=0.7)
            if eef[2] > self._table_z + 0.5 * self.carry_dz:
                self._advance("carry")
            return action
        shift = np.append(peg[:2] + self.place_err - center[:2], 0.0)
        moved = 0.0 if self._prev_eef is None else float(np.linalg.norm(eef - self._prev_eef))
        self._prev_eef = eef.copy()
        if self.phase == "carry":
            target = eef + shift
            target[2] = carry_z
            action, _, _ = self._goto(p, target, final_yaw, CLOSED, speed=0.8, rot_speed=0.4)
            aligned = np.linalg.norm(shift) < 0.005 and abs(remaining) < 0.08
            if aligned and moved < 0.002 and abs(eef[2] - carry_z) < 0.02:
                self._advance("lower", precise=True)
            return action
        if self.phase == "lower":
            # descend only while centred, unless the nut is already around the peg
            peg_top = float(peg[2] + p["peg1_size"][2])
            engaged = center[2] - _NUT_HALF_H < peg_top - 0.005
            target = eef + shift
            if engaged or np.linalg.norm(shift) < 0.004:
                target[2] = self._table_z + 0.002
            else:
                target[2] = eef[2] + (peg_top + _NUT_HALF_H + 0.015 - center[2])
            action, err, _ = self._goto(p, target, final_yaw, CLOSED, speed=0.4, rot_speed=0.4)
            if (engaged and abs(eef[2] - self._table_z) < 0.008) or self.phase_steps > 80:
                self._advance("open")
            return action
        if self.phase == "open":
            action, _, _ = self._goto(p, eef, final_yaw, OPEN, speed=0.1, rot_speed=0.2)
            if self.phase_steps >= self.open_steps:
                self._retreat_z = float(eef[2]) + self.retreat_m
                self._advance("retreat")
            return action
        action, err, _ = self._goto(
            p, [eef[0], eef[1], self._retreat_z], final_yaw, OPEN, speed=0.6
        )
        if err < 0.02 or np.linalg.norm(eef - center) > 0.07:
            self.done = True
        return action
