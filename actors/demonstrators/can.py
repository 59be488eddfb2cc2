"""PickPlaceCan: grasp the can from above, carry it over its target bin, lower, release, retreat."""

from __future__ import annotations

import numpy as np

from actors.demonstrators.stack import PickPlaceDemonstrator


class CanDemonstrator(PickPlaceDemonstrator):
    """PickPlaceCan operator; the can is a vertical cylinder, so any finger yaw grasps it."""

    OBJECT = "Can"
    YAW_SYMMETRY = None
    GRASP_DZ = (0.0, 0.01)
    CARRY_ABOVE_M = 0.10
    RELEASE_ABOVE_M = 0.06
    """Height of the can's centre above the target bin floor at release, metres (it drops the
    rest; the env counts it in the bin only below 0.1 m above the bin)."""

    TOWARDS_ROBOT_M = (0.06, 0.07)
    """Offset (x, y) from the target quadrant's centre towards the robot, metres: the quadrant
    (0.195 x 0.245 m) centre is beyond the Panda's reach at carry height, its near part is not."""

    def _place(self, p: dict[str, np.ndarray]) -> np.ndarray:
        target = p["target_pos"]
        dx, dy = self.TOWARDS_ROBOT_M
        dy = dy if target[1] > 0 else -dy
        return np.array([target[0] - dx, target[1] - dy, target[2] + self.RELEASE_ABOVE_M])
