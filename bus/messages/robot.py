"""The real-robot contract: what a robot driver (ROS 2 bridge, vendor SDK script) exchanges with
an autoil actor. See ``docs/robot-contract.md``.

Times: every ``t_ns`` is the *driver's* monotonic clock. The actor schedules actions relative to
the observation it acted on, so no clock synchronisation between machines is needed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id

# Array fields keep a bare ``np.ndarray`` (hence ``type: ignore[type-arg]``): the codec reads
# these annotations at run time and matches ``tp is np.ndarray``; ``np.ndarray[...]`` is not.


@dataclass(frozen=True)
class RobotObs:
    """Driver -> actor, on ``Keys.robot_obs(cell)`` at the control rate (best effort)."""

    TYPE: ClassVar[str] = "RobotObs"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: one step of a real cell's cameras (three 640x480 RGB frames are 2.8 MB)
    MAX_BYTES: ClassVar[int] = 16 * 2**20
    MAX_ITEMS: ClassVar[int] = 1024
    cell: str
    seq: int
    """Increments by one per observation; a gap means observations were dropped."""
    t_ns: int
    """Driver monotonic time at which the observation was taken."""
    obs: Mapping[str, np.ndarray]  # type: ignore[type-arg]
    estopped: bool = False
    """The driver is in emergency stop: it executes no actions until released."""

    def __post_init__(self) -> None:
        check_id(self.cell, "cell")
        checks.non_negative_int(self.seq, "seq")
        checks.time_ns(self.t_ns, "t_ns")
        for key, arr in self.obs.items():
            check_id(key, "observation key")
            checks.array(arr, f"obs[{key!r}]", finite=True)


@dataclass(frozen=True)
class RobotActions:
    """Actor -> driver, on ``Keys.robot_actions(cell)``: a chunk of timestamped actions.

    ``t_ns[i]`` is when (driver clock) ``actions[i]`` should take effect. A newer chunk replaces
    what older ones scheduled at or after its first timestamp; earlier actions still run. After
    the last scheduled timestamp the driver holds still.
    """

    TYPE: ClassVar[str] = "RobotActions"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: a chunk of Ta x Da actions
    MAX_BYTES: ClassVar[int] = 1 * 2**20
    cell: str
    seq: int
    actions: np.ndarray  # type: ignore[type-arg]
    """(Ta, Da) float, finite."""
    t_ns: np.ndarray  # type: ignore[type-arg]
    """(Ta,) int64, increasing, driver monotonic clock."""
    obs_seq: int = 0
    """The observation these actions were computed from (latency accounting)."""

    def __post_init__(self) -> None:
        check_id(self.cell, "cell")
        checks.non_negative_int(self.seq, "seq")
        checks.array(self.actions, "actions", ndim=2, kinds="f", finite=True)
        checks.times_ns(self.t_ns, "t_ns", increasing=True)
        checks.non_negative_int(self.obs_seq, "obs_seq")
        if self.t_ns.shape[0] != self.actions.shape[0]:
            raise ValidationError("actions and t_ns differ in length")


@dataclass(frozen=True)
class RobotEStop:
    """Either side, on ``Keys.robot_estop(cell)``: engage the emergency stop. A driver obeys
    ``engage = true`` from anyone allowed to put on the key and never releases on this key
    (``engage = false`` is refused and counted): a release is a :class:`RobotEStopRelease`, the
    operator's alone."""

    TYPE: ClassVar[str] = "RobotEStop"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    cell: str
    engage: bool
    reason: str = ""
    source: Literal["actor", "driver", "operator"] = "actor"

    def __post_init__(self) -> None:
        check_id(self.cell, "cell")


@dataclass(frozen=True)
class RobotEStopRelease:
    """Operator -> driver, on ``Keys.robot_estop_release(cell)``: release the emergency stop.

    Only the operator role may put on that key (broker_cfg/lan-secure-router.json5); the driver
    releases only on it, for its own cell, and logs who released it (``by``)."""

    TYPE: ClassVar[str] = "RobotEStopRelease"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    cell: str
    by: str
    """Who released it: the person (or operator tool) that checked the robot is safe."""
    reason: str = ""

    def __post_init__(self) -> None:
        check_id(self.cell, "cell")
        if not isinstance(self.by, str) or not self.by.strip() or len(self.by) > 200:
            raise ValidationError("an e-stop release names who released it (by: 1-200 chars)")
        if not isinstance(self.reason, str) or len(self.reason) > 500:
            raise ValidationError("reason: a string of at most 500 characters")
