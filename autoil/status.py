"""``autoil status``: who is on the bus.

Lists every autoil process holding a liveliness token in the fleet, with the state of its
application heartbeat (``hung`` when the token lives but the main loop stopped answering).
Exits 0 when anybody answered, 1 when nobody is reachable.

``status`` joins as a Zenoh *client* unless ``--mode`` says otherwise: a client sees the whole
fleet through the router or peer it connects to, without opening links to every peer (a frozen
peer would stall those links).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

from bus.errors import BusError, ConfigError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.liveness import Member, survey
from bus.session import Bus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil status", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print a JSON list of members")
    p.add_argument("--timeout", type=float, default=1.5, help="seconds to wait for answers")
    p.add_argument("--wait", type=float, default=0.5, help="seconds to let the session connect")
    add_bus_flags(p)
    return p


def render(members: list[Member]) -> str:
    lines = [f"{'ROLE':<10} {'ID':<36} {'HEARTBEAT':<10} {'TICK AGE':>9}"]
    for m in members:
        age = f"{m.tick_age_s:.2f}s" if m.tick_age_s is not None else "-"
        state = "HUNG" if m.hung else m.heartbeat
        lines.append(f"{m.role:<10} {m.id:<36} {state:<10} {age:>9}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose - 1)
    try:
        cfg = resolve(args).bus
    except ConfigError as exc:
        print(f"autoil status: {exc}", file=sys.stderr)
        return 2
    if args.mode is None and cfg.mode == "peer":
        cfg = replace(cfg, mode="client")
    try:
        with Bus(cfg, "status", f"status-{os.getpid()}") as bus:
            time.sleep(args.wait)
            members = survey(bus, timeout_s=args.timeout)
    except BusError as exc:  # a client finds no router or peer at its endpoints
        print(f"autoil status: {exc}", file=sys.stderr)
        members = []
    if not members:
        connect, listen = cfg.endpoints()
        print(
            f"autoil status: nobody reachable on fleet {cfg.fleet!r} "
            f"(connect={list(connect)}, listen={list(listen)})",
            file=sys.stderr,
        )
        if args.json:
            print("[]")
        return 1
    print(json.dumps([m.to_json() for m in members]) if args.json else render(members))
    return 0
