"""A small simulated robot driver that speaks exactly the robot contract (docs/robot-contract.md).

    python -m actors.robot.sim_driver --cell arm-0 --connect tcp/127.0.0.1:7447

The "robot" is a point end effector with a gripper: an action (Da = 7, OSC-style deltas) moves
the end effector by ``action[:3] * 0.05`` m and sets the gripper from ``action[6]``. It publishes
``RobotObs`` (``eef_pos`` (3,), ``gripper`` (1,)) at ``--hz``, applies each action when its
timestamp comes due (a newer chunk replaces what an older one scheduled from its first timestamp
on), holds still after the last one, and obeys emergency stops. Its ``Heartbeat`` makes it
visible in ``autoil status``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from bus.flags import add_bus_flags, resolve, setup_logging, stop_on_signals
from bus.liveness import Heartbeat
from bus.messages import RobotActions, RobotEStop, RobotEStopRelease, RobotObs
from bus.session import Bus


class SimRobot:
    def __init__(self, bus: Bus, cell: str, hz: float):
        self.bus, self.cell, self.hz = bus, cell, hz
        self.eef = np.zeros(3)
        self.gripper = np.array([-1.0])
        self.estopped = False
        self.applied = 0
        self._lock = threading.Lock()
        self._pending: list[tuple[int, np.ndarray]] = []
        bus.subscribe(bus.keys.robot_actions(cell), RobotActions, self._on_actions)
        self.released_by = ""
        bus.subscribe(bus.keys.robot_estop(cell), RobotEStop, self._on_estop)
        bus.subscribe(bus.keys.robot_estop_release(cell), RobotEStopRelease, self._on_release)
        self._send = bus.publisher(bus.keys.robot_obs(cell), best_effort=True)

    def _on_actions(self, _k: str, msg: RobotActions) -> None:
        if msg.cell != self.cell:
            self.bus.count_error(
                "cell_mismatch", _k, f"actions for {msg.cell!r} on {self.cell!r}'s key"
            )
            return
        if msg.actions.shape[1:] != (7,):
            self.bus.count_error("validation", _k, f"actions {msg.actions.shape} for {msg.cell}")
            return
        new = list(zip(msg.t_ns.tolist(), np.array(msg.actions)))
        with self._lock:  # the new chunk replaces what is scheduled from its first time on
            first = new[0][0] if new else None
            self._pending = [p for p in self._pending if first is None or p[0] < first] + new

    def _on_estop(self, _k: str, msg: RobotEStop) -> None:
        """Engage, whatever cell the message names (failing safe: it came on this cell's key; a
        mismatch is counted). Never release here: ``engage = false`` is refused and counted (a
        release is the operator's, on its own key: :meth:`_on_release`)."""
        if msg.cell != self.cell:
            self.bus.count_error(
                "cell_mismatch", _k, f"e-stop for {msg.cell!r} on {self.cell!r}'s key"
            )
        if not msg.engage:
            self.bus.count_error(
                "unauthorized",
                _k,
                "an e-stop is released only by the operator, on robot/CELL/estop/release",
            )
            return
        with self._lock:
            self.estopped = True
            self._pending = []

    def _on_release(self, _k: str, msg: RobotEStopRelease) -> None:
        """The operator's release (only that role may put on the key), for this cell only."""
        if msg.cell != self.cell:
            self.bus.count_error(
                "cell_mismatch", _k, f"release for {msg.cell!r} on {self.cell!r}'s key"
            )
            return
        with self._lock:
            was, self.estopped, self._pending = self.estopped, False, []
            self.released_by = msg.by
        if was:
            print(f"e-stop of {self.cell} released by {msg.by}: {msg.reason}", flush=True)

    def step(self, seq: int) -> None:
        now = time.monotonic_ns()
        with self._lock:
            while self._pending and self._pending[0][0] <= now and not self.estopped:
                _, action = self._pending.pop(0)
                self.eef = self.eef + np.clip(action[:3], -1, 1) * 0.05
                self.gripper = np.array([1.0 if action[6] > 0 else -1.0])
                self.applied += 1
            obs = {
                "eef_pos": self.eef.astype(np.float32),
                "gripper": self.gripper.astype(np.float32),
            }
            self._send(RobotObs(cell=self.cell, seq=seq, t_ns=now, obs=obs, estopped=self.estopped))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sim_driver", description=__doc__.split("\n\n")[0])
    p.add_argument("--cell", default="arm-0")
    p.add_argument("--hz", type=float, default=20.0)
    add_bus_flags(p)
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    stop = stop_on_signals()
    with Bus(resolve(args).bus, "robot-driver", args.cell) as bus:
        robot, hb = SimRobot(bus, args.cell, args.hz), Heartbeat(bus)
        print(f"sim robot {args.cell} at {args.hz} Hz", flush=True)
        seq, t_next = 0, time.monotonic()
        while not stop.is_set():
            robot.step(seq)
            hb.tick(applied=str(robot.applied))
            seq += 1
            t_next += 1.0 / args.hz
            stop.wait(max(0.0, t_next - time.monotonic()))
        hb.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
