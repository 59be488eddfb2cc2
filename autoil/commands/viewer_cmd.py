"""``autoil viewer``: bridge the fleet's live telemetry into one Rerun recording.

    autoil viewer --save fleet.rrd --connect tcp/H:7447
    autoil viewer --spawn | --web | --connect-viewer rerun+http://127.0.0.1:9876/proxy

Subscribes to ``telemetry/**`` and the cells' status, and logs them under entity paths that
mirror the bus keys (see :mod:`telemetry.bridge`), with a default blueprint: one column per cell
(cameras, end-effector path, actions, events), success rates, learner curves, the store.
One recording id per fleet run (``--run-id``, or ``--recording-id`` verbatim). Runs until
SIGINT/SIGTERM (or ``--duration`` seconds), then flushes the recording and exits. Actors send
telemetry only with ``autoil actor --telemetry``; the other services always do.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from bus.errors import BusError, ConfigError
from bus.flags import add_bus_flags, resolve
from bus.runner import Exit, run_command, serve
from bus.session import Bus


def build_parser() -> argparse.ArgumentParser:
    from telemetry.sinks import add_sink_flags

    p = argparse.ArgumentParser(prog="autoil viewer", description=__doc__.split("\n\n")[0])
    add_sink_flags(p)
    p.add_argument("--run-id", help="fleet run id (recording id = FLEET-RUN_ID)")
    p.add_argument("--recording-id", help="Rerun recording id (overrides --run-id)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--id", dest="node_id", help="node id (default viewer-PID)")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(
        "viewer",
        args.verbose,
        lambda stop: _bridge(args, stop),
        exits=(Exit((BusError, ConfigError, ValueError)),),
    )


def _bridge(args: argparse.Namespace, stop: threading.Event) -> int:
    from telemetry.bridge import RerunBridge
    from telemetry.sinks import close_recording, open_recording, recording_id

    cfg = resolve(args).bus
    rec_id = args.recording_id or recording_id(cfg.fleet, args.run_id)
    rec = open_recording(args, rec_id)
    bridge = RerunBridge(rec)
    deadline = time.monotonic() + args.duration if args.duration else None

    def step() -> dict[str, str]:
        bridge.pump(0.1)
        if deadline is not None and time.monotonic() >= deadline:
            stop.set()  # --duration: as if told to stop
        return {"logged": str(bridge.logged), "dropped": str(bridge.dropped)}

    seen: set[tuple[str, str]] = set()
    try:
        with Bus(cfg, "viewer", args.node_id or f"viewer-{os.getpid()}") as bus:
            bridge.attach(bus)
            bus.on_liveliness(lambda role, node, alive: alive and seen.add((role, node)))
            print(f"autoil viewer: recording {rec_id} of fleet {cfg.fleet!r}", flush=True)
            serve(bus, stop, step, state="bridging")
    finally:
        bridge.finish()
        close_recording(rec)
    print(
        f"autoil viewer: {bridge.logged} samples logged, {bridge.dropped} dropped, "
        f"{bridge.errors} errors",
        flush=True,
    )
    others = seen - {("viewer", args.node_id or f"viewer-{os.getpid()}")}
    if bridge.logged == 0 and not others:  # it bridged nothing: say why, do not pass as success
        connect, listen = cfg.endpoints()
        where = ", ".join(connect or listen) or "(zenoh config)"
        print(
            f"autoil viewer: no process of fleet {cfg.fleet!r} was seen at {where} and no "
            "telemetry arrived: is the fleet running there (autoil status --connect ...) and "
            "this the right --connect / --fleet?",
            file=sys.stderr,
            flush=True,
        )
        return 1
    return 0
