"""A real robot cell: observations in, timestamped action chunks out, over Zenoh.

The robot side is a driver process (a ROS 2 bridge, a vendor SDK script, or
:mod:`actors.robot.sim_driver`) that publishes ``RobotObs`` at its control rate and executes
``RobotActions`` at their timestamps. Clocks: the driver stamps observations with its own
monotonic clock; this cell maps the actor's monotonic timestamps onto the driver's clock through
the newest observation (driver time + time elapsed here since it arrived), so the two machines need
no clock synchronisation beyond a steady rate.

Safety: if no observation arrives for ``timeout_s``, the cell engages the emergency stop and
raises :class:`RobotLost` in the control loop; ``estop()`` engages it on request. A driver must
hold still once the last timestamp of the latest chunk has passed (so a dead actor stops the arm).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

import numpy as np

from bus.messages import RobotActions, RobotEStop, RobotObs
from bus.session import Bus


class RobotLost(RuntimeError):
    """The driver stopped answering (no observation within the timeout) or is estopped."""


class RobotCell:
    """``autoil.core.Cell`` for a robot driven over the bus."""

    def __init__(self, bus: Bus, cell: str, control_hz: float, timeout_s: float = 1.0):
        self.bus, self.cell = bus, cell
        self.control_hz = control_hz
        self.timeout_s = timeout_s
        self._cond = threading.Condition()
        self._latest: RobotObs | None = None
        self._received_ns = 0
        self._consumed_seq = -1
        self._action_seq = 0
        self._last_driver_t = -(2**62)
        self.dropped_obs = 0
        self._send_actions = bus.publisher(bus.keys.robot_actions(cell))
        self._send_estop = bus.publisher(bus.keys.robot_estop(cell))
        bus.subscribe(bus.keys.robot_obs(cell), RobotObs, self._on_obs)

    def _on_obs(self, _key: str, msg: RobotObs) -> None:
        if msg.cell != self.cell:
            self.bus.count_error("validation", _key, f"observation of cell {msg.cell}")
            return
        with self._cond:
            if self._latest is not None and msg.seq <= self._latest.seq:
                return  # late or duplicated
            if self._latest is not None:
                self.dropped_obs += msg.seq - self._latest.seq - 1
            self._latest, self._received_ns = msg, time.monotonic_ns()
            self._cond.notify_all()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Block until the driver's first observation arrives; RobotLost after ``timeout_s``."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._latest is not None, timeout_s):
                raise RobotLost(f"no observation from robot {self.cell} within {timeout_s:.1f} s")

    def get_obs(self) -> Mapping[str, np.ndarray]:
        """The next observation newer than the last one returned (waits up to one control
        period, then returns the newest one again); RobotLost past ``timeout_s`` of silence."""
        period_s = 1.0 / self.control_hz
        with self._cond:
            self._cond.wait_for(
                lambda: self._latest is not None and self._latest.seq > self._consumed_seq, period_s
            )
            latest = self._latest
            age_s = (time.monotonic_ns() - self._received_ns) / 1e9
        if latest is None or age_s > self.timeout_s:
            self.estop(f"no observation for {age_s:.2f} s")
            raise RobotLost(f"robot {self.cell} silent for {age_s:.2f} s: emergency stop engaged")
        if latest.estopped:
            raise RobotLost(f"robot {self.cell} is in emergency stop")
        self._consumed_seq = latest.seq
        return latest.obs

    def exec_actions(self, actions: np.ndarray, timestamps_ns: np.ndarray) -> None:
        """Send actions (Ta,Da) to take effect at actor monotonic times (Ta,); never blocks."""
        with self._cond:
            latest, received = self._latest, self._received_ns
        if latest is None:
            raise RobotLost("exec_actions before the first observation")
        driver_t = latest.t_ns + (np.asarray(timestamps_ns, dtype=np.int64) - received)
        # Latency jitter can map a later action before an earlier one; keep times increasing so
        # a new chunk never replaces actions the driver has not run yet.
        driver_t = np.maximum(driver_t, self._last_driver_t + 1 + np.arange(len(driver_t)))
        self._last_driver_t = int(driver_t[-1])
        self._action_seq += 1
        self._send_actions(
            RobotActions(
                cell=self.cell,
                seq=self._action_seq,
                actions=np.asarray(actions, dtype=np.float32),
                t_ns=driver_t.astype(np.int64),
                obs_seq=latest.seq,
            )
        )

    def estop(self, reason: str) -> None:
        """Engage the emergency stop (reliable publication)."""
        self._send_estop(RobotEStop(cell=self.cell, engage=True, reason=reason[:500]))

    def close(self) -> None:
        """Nothing to release: the bus belongs to the caller."""
