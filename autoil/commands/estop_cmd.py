"""``autoil estop CELL``: engage a robot cell's emergency stop, or release it (``--release``).

    autoil estop arm-3 --reason "person in the cell"            # engage (anyone allowed may)
    autoil estop arm-3 --release --by alice --reason "checked"  # release: the operator's alone

An engage is a ``RobotEStop`` on ``robot/CELL/estop``; a release a ``RobotEStopRelease`` on
``robot/CELL/estop/release``, which the shipped router rules let only the operator role put on
(use the operator's client config on a secure fleet) and which names who released it (``--by``,
logged by the driver). Waits (``--timeout``) for the cell's driver to be on the bus, so the
message is not sent into the void; exits 1 when it is not. See docs/robot-contract.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.keys import check_id
from bus.messages import RobotEStop, RobotEStopRelease
from bus.session import Bus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil estop", description=__doc__.split("\n\n")[0])
    p.add_argument("cell", help="the robot cell (its driver's id)")
    p.add_argument("--release", action="store_true", help="release instead of engage")
    p.add_argument("--by", default="", help="--release: who checked the cell and releases it")
    p.add_argument("--reason", default="", help="why (logged by the driver)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the driver")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        cell = check_id(args.cell, "cell")
        if args.release:
            msg: RobotEStop | RobotEStopRelease = RobotEStopRelease(cell, args.by, args.reason)
        else:
            msg = RobotEStop(cell, engage=True, reason=args.reason, source="operator")
        cfg = resolve(args).bus
        with Bus(cfg, "operator", f"estop-{os.getpid()}") as bus:
            deadline = time.monotonic() + args.timeout
            while ("robot-driver", cell) not in bus.alive() and time.monotonic() < deadline:
                time.sleep(0.2)
            if ("robot-driver", cell) not in bus.alive():
                print(f"autoil estop: no driver of cell {cell} on the bus", file=sys.stderr)
                return 1
            key = bus.keys.robot_estop_release(cell) if args.release else bus.keys.robot_estop(cell)
            bus.put(key, msg)
            time.sleep(0.5)  # let the reliable put leave before the session closes
    except (MessageError, ConfigError, BusError) as exc:
        print(f"autoil estop: {exc}", file=sys.stderr)
        return 2
    what = f"released by {args.by}" if args.release else "engaged"
    print(f"e-stop of {cell} {what}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
