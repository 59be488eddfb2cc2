"""``autoil operator``: the people's side of the reset service's operator queue.

    autoil operator [--json]                                  # list open requests
    autoil operator --resolve ID --seconds S --operator NAME  # mark one done (S: time it took)

Listing queries the reset service's ``operator/queue`` (exit 1 when no service answers).
Resolving publishes an ``OperatorResolution`` and then waits until the request has left the
queue, so exit 0 means the service recorded it and the cell continues (exit 1: not confirmed
within ``--wait`` seconds, e.g. an unknown id).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from bus import messages as m
from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.session import Bus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil operator", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="one JSON object per open request")
    p.add_argument("--resolve", metavar="ID", help="mark this request done")
    p.add_argument("--seconds", type=float, help="how long the person worked on it (--resolve)")
    p.add_argument("--operator", default="", help="who resolved it (--resolve)")
    p.add_argument("--note", default="", help="free text kept with the resolution")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait for confirmation")
    add_bus_flags(p)
    return p


def open_requests(bus: Bus, timeout_s: float = 3.0) -> list[m.OperatorRequest]:
    """Every open request of every reset service that answers (raises BusTimeout if none)."""
    return list(bus.query(bus.keys.operator_queue(), None, m.OperatorQueue, timeout_s).requests)


def _list(bus: Bus, as_json: bool) -> int:
    reqs = open_requests(bus)
    now = time.time_ns()
    for r in reqs:
        age_s = max(0.0, (now - r.t_unix_ns) / 1e9) if r.t_unix_ns else 0.0
        if as_json:
            print(
                json.dumps(
                    {
                        "request_id": r.request_id,
                        "cell": r.cell,
                        "kind": r.kind,
                        "reason": r.reason,
                        "age_s": round(age_s, 1),
                    }
                )
            )
        else:
            print(f"{r.request_id}  {r.cell}  {r.kind}  {age_s:6.1f}s  {r.reason}")
    if not reqs and not as_json:
        print("no open operator requests")
    return 0


def _resolve(bus: Bus, args: argparse.Namespace) -> int:
    res = m.OperatorResolution(
        request_id=args.resolve,
        operator=args.operator,
        seconds=args.seconds,
        note=args.note,
        t_unix_ns=time.time_ns(),
    )
    deadline = time.monotonic() + args.wait
    while True:
        bus.put(bus.keys.operator_resolution(args.resolve), res)
        time.sleep(0.3)
        if all(r.request_id != args.resolve for r in open_requests(bus)):
            print(f"resolved {args.resolve} ({args.seconds:g} s by {args.operator})")
            return 0
        if time.monotonic() > deadline:
            print(f"autoil operator: {args.resolve} is still open (unknown id?)", file=sys.stderr)
            return 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.resolve and (args.seconds is None or not args.operator):
        print("autoil operator: --resolve needs --seconds S and --operator NAME", file=sys.stderr)
        return 2
    try:
        resolved = resolve(args)
        with Bus(resolved.bus, "operator", f"operator-{time.time_ns() % 10**9}") as bus:
            return _resolve(bus, args) if args.resolve else _list(bus, args.json)
    except (MessageError, ValueError) as exc:
        print(f"autoil operator: {exc}", file=sys.stderr)
        return 2
    except (BusError, ConfigError) as exc:
        print(f"autoil operator: {exc}", file=sys.stderr)
        return 1
