"""``autoil router``: a Zenoh router for fleets (a Python session in router mode).

Listens on ``tcp/127.0.0.1:7447`` unless told otherwise (``--listen``, or a JSON5 file from
``broker_cfg/``), holds the liveliness token ``autoil/{fleet}/alive/router/{id}`` and a heartbeat,
and runs until SIGINT/SIGTERM. The official ``zenohd`` (or its container image) is an equivalent
alternative: autoil needs no router plugins.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import threading
from dataclasses import replace

from bus.config import DEFAULT_ENDPOINT
from bus.flags import add_bus_flags, resolve
from bus.runner import run_command, serve
from bus.session import Bus

log = logging.getLogger("autoil.router")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="autoil router",
        description=__doc__.split("\n\n")[0],
        epilog=f"With neither --listen nor a Zenoh --config it listens on {DEFAULT_ENDPOINT}: "
        "this machine only. For a fleet, listen where the other machines reach it, e.g. "
        "--listen tcp/0.0.0.0:7447, or use a broker_cfg/ config (deploy/README.md).",
    )
    p.add_argument("--id", default=f"{socket.gethostname()}-{os.getpid()}", help="router id")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("router", args.verbose, lambda stop: _route(args, stop))


def _route(args: argparse.Namespace, stop: threading.Event) -> None:
    resolved = resolve(args)
    cfg = replace(resolved.bus, mode="router")
    node_id = args.id.replace("_", "-")
    with Bus(cfg, "router", node_id) as bus:
        _, listen = cfg.endpoints()
        print(
            f"autoil router {node_id} listening on {', '.join(listen) or '(zenoh config)'}",
            flush=True,
        )
        serve(bus, stop, lambda: None, wait_s=bus.cfg.heartbeat_interval_s / 2)  # heartbeat only
