"""The command-line flags every ``autoil`` subcommand shares (zenoh-python example style).

``--mode``, ``--connect``, ``--listen`` and ``--fleet`` set the bus; ``--config FILE`` may be
given several times: a ``.json5``/``.json`` file is a Zenoh configuration (TLS, auth, ACL), a
``.toml`` file is an autoil configuration (tables per service); ``--set section.key=value``
overrides one TOML value.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bus import config as cfglib
from bus.config import BusConfig
from bus.errors import ConfigError


def add_bus_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh session mode")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable)",
    )
    g.add_argument("--fleet", help="fleet name (key prefix autoil/FLEET/)")
    g.add_argument(
        "--config",
        "-c",
        action="append",
        default=[],
        metavar="FILE",
        help="FILE.toml: autoil config; FILE.json5: Zenoh config (repeatable)",
    )
    g.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help='override one config value (TOML syntax), e.g. --set store.root="/data"',
    )
    g.add_argument("-v", "--verbose", action="count", default=0, help="more log output")


@dataclass(frozen=True)
class Resolved:
    """The resolved configuration sources of one command line."""

    bus: BusConfig
    data: dict[str, Any]
    """Merged TOML data (all files, then --set overrides)."""
    toml_files: tuple[str, ...]


def resolve(args: argparse.Namespace, base_data: dict[str, Any] | None = None) -> Resolved:
    """Layer code defaults -> TOML files -> ``--set`` -> connection flags."""
    data: dict[str, Any] = dict(base_data or {})
    zenoh_files, toml_files = [], []
    for path in args.config:
        suffix = Path(path).suffix.lower()
        if suffix in (".json5", ".json"):
            zenoh_files.append(path)
        elif suffix == ".toml":
            toml_files.append(path)
            for section, table in cfglib.read_toml(path).items():
                if isinstance(table, dict) and isinstance(data.get(section), dict):
                    data[section] = {**data[section], **table}
                else:
                    data[section] = table
        else:
            raise ConfigError(f"--config {path}: expected a .toml (autoil) or .json5 (Zenoh) file")
    if len(zenoh_files) > 1:
        raise ConfigError("give at most one Zenoh .json5 config")
    data = cfglib.merge(data, args.set)
    bus = cfglib.load(BusConfig, data, "bus")
    changes: dict[str, Any] = {}
    if args.mode:
        changes["mode"] = args.mode
    if args.connect:
        changes["connect"] = tuple(e for arg in args.connect for e in arg.split(",") if e)
    if args.listen:
        changes["listen"] = tuple(e for arg in args.listen for e in arg.split(",") if e)
    if args.fleet:
        changes["fleet"] = args.fleet
    if zenoh_files:
        changes["zenoh_config"] = zenoh_files[0]
        file_mode = _mode_of_zenoh_file(zenoh_files[0])
        if file_mode and not args.mode and "mode" not in (data.get("bus") or {}):
            changes["mode"] = file_mode  # e.g. broker_cfg/lan-secure-client.json5 says client
    try:
        bus = replace(bus, **changes)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return Resolved(bus=bus, data=data, toml_files=tuple(toml_files))


def _mode_of_zenoh_file(path: str) -> str | None:
    """The ``mode`` a Zenoh JSON5 file sets (None when it sets none or cannot be read here; an
    unreadable file is reported when the session opens). A file's mode is honoured unless
    ``--mode`` or ``bus.mode`` says otherwise: a client config must not silently become a peer
    (peers gossip and connect to each other directly, past the router's access control)."""
    import zenoh  # late import: ``autoil --help`` and the TOML-only paths stay light

    try:
        mode = json.loads(zenoh.Config.from_file(path).get_json("mode"))  # null when unset
    except Exception:  # zenoh raises its own error type for invalid files
        return None
    return mode if mode in ("peer", "client", "router") else None


def setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * min(verbosity, 2) if verbosity else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if verbosity < 2:
        logging.getLogger("zenoh").setLevel(logging.WARNING)


def stop_on_signals(shutdown_grace_s: float | None = None) -> threading.Event:
    """An event that SIGINT and SIGTERM set: a service's main loop runs until it is set, then
    finishes what it is doing and closes cleanly. Call from the main thread.

    ``shutdown_grace_s``: a service that must be gone soon after it is told to stop (one with no
    data of its own to deliver, e.g. the learner) is ended that many seconds after the signal if
    it is still running: faulthandler's watchdog (a C thread that needs no GIL, so it also fires
    when a shutdown is stuck inside a native call holding the GIL) writes every thread's stack to
    stderr and exits with status 1. An orphan whose shutdown sticks can then not live on loading
    the machine, and its log says where it was stuck."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if shutdown_grace_s is not None and not stop.is_set():
            import faulthandler

            print(
                f"signal {signum}: stopping (ended in {shutdown_grace_s:.0f} s with the stacks "
                "of all threads if the shutdown is stuck)",
                file=sys.stderr,
                flush=True,
            )
            faulthandler.dump_traceback_later(shutdown_grace_s, exit=True)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return stop
