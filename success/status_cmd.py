"""``autoil success status``: rolling success rates and raised stationarity alarms.

Asks every success service on the bus (``success/status/*``) for its ``SuccessStatus`` and
prints one table per service (``--json``: a JSON list). Joins as a Zenoh client unless ``--mode``
says otherwise (like ``autoil status``). Exit 0 when a service answered, 1 when none did.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import replace

from bus import codec
from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.messages import SuccessStatus
from bus.session import Bus


def collect(bus: Bus, timeout_s: float) -> list[SuccessStatus]:
    """Every success service's status (undecodable answers are counted and skipped)."""
    out = []
    for key, payload in bus.query_all(bus.keys.success_status_all(), None, timeout_s):
        try:
            out.append(codec.decode(payload, SuccessStatus))
        except MessageError as exc:
            bus.count_error(exc.code, key, str(exc))
    return sorted(out, key=lambda s: s.node_id)


def render(status: SuccessStatus) -> str:
    lines = [
        f"success service {status.node_id}: {status.tagged} tagged, {status.errors} errors, "
        f"queue {status.queue_depth}, overflows {status.overflows}",
        f"  {'SCOPE':<7} {'ID':<24} {'POLICY':<20} {'RATE':>6} {'N':>4} {'TOTAL':>6}",
    ]
    for r in status.rates:
        lines.append(
            f"  {r.scope:<7} {r.scope_id:<24} {r.policy_version:<20} "
            f"{100 * r.rate:>5.1f}% {r.n:>4} {r.total:>6}"
        )
    for a in status.alarms:
        lines.append(
            f"  ALARM {a.scope} {a.scope_id} {a.policy_version}: "
            f"{a.baseline_successes}/{a.baseline_n} -> {a.recent_successes}/{a.recent_n} "
            f"(z={a.z:.2f}; {a.rule})"
        )
    if not status.alarms:
        lines.append("  no alarms")
    return "\n".join(lines)


def to_json(status: SuccessStatus) -> dict:
    out = dataclasses.asdict(status)
    for row, r in zip(out["rates"], status.rates):
        row["rate"] = r.rate
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil success status", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=1.5, help="seconds to wait for answers")
    p.add_argument("--wait", type=float, default=0.5, help="seconds to let the session connect")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose - 1)
    try:
        cfg = resolve(args).bus
        if args.mode is None and cfg.mode == "peer":
            cfg = replace(cfg, mode="client")
        with Bus(cfg, "status", f"success-status-{os.getpid()}") as bus:
            time.sleep(args.wait)
            found = collect(bus, args.timeout)
    except (BusError, ConfigError) as exc:
        print(f"autoil success status: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([to_json(s) for s in found]))
    else:
        print("\n".join(render(s) for s in found) or "no success service answered")
    return 0 if found else 1
