"""``autoil status``: who is on the bus.

Lists every autoil process holding a liveliness token in the fleet, with the state of its
application heartbeat (``hung`` when the token lives but the main loop stopped answering), and
the success services' active stationarity (drift) alarms.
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

from bus import codec
from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.liveness import Member, survey
from bus.messages.success import SuccessStatus
from bus.session import Bus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil status", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print a JSON list of members")
    p.add_argument("--timeout", type=float, default=1.5, help="seconds to wait for answers")
    p.add_argument("--wait", type=float, default=0.5, help="seconds to let the session connect")
    add_bus_flags(p)
    return p


def success_alarms(bus: Bus, timeout_s: float) -> list[dict]:
    """Active stationarity alarms of every success service (one query, empty when none)."""
    out = []
    for key, payload in bus.query_all(bus.keys.success_status_all(), None, timeout_s):
        try:
            status = codec.decode(payload, SuccessStatus)
        except MessageError as exc:
            bus.count_error(exc.code, key, str(exc))
            continue
        out += [{"service": status.node_id, "scope": f"{a.scope}:{a.scope_id}",
                 "policy_version": a.policy_version,
                 "baseline": f"{a.baseline_successes}/{a.baseline_n}",
                 "recent": f"{a.recent_successes}/{a.recent_n}", "z": round(a.z, 2)}
                for a in status.alarms]  # fmt: skip
    return out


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
            alarms = (success_alarms(bus, args.timeout)
                      if any(m.role == "success" for m in members) else [])  # fmt: skip
    except BusError as exc:  # a client finds no router or peer at its endpoints
        print(f"autoil status: {exc}", file=sys.stderr)
        members, alarms = [], []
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
    if args.json:
        print(json.dumps([dict(m.to_json(), **({"alarms": alarms} if m.role == "success" else {}))
                          for m in members]))  # fmt: skip
        return 0
    print(render(members))
    for a in alarms:
        print(f"DRIFT ALARM ({a['service']}): {a['scope']} policy {a['policy_version']}: success "
              f"{a['baseline']} earlier -> {a['recent']} recently (z={a['z']})")  # fmt: skip
    return 0
