"""``autoil status``: who is on the bus.

Lists every autoil process holding a liveliness token in the fleet, with the state of its
application heartbeat (``hung`` when the token lives but the main loop stopped answering), and
the success services' active stationarity (drift) alarms.
Exits 0 when anybody answered, 1 when nobody is reachable.

``--watch``: a live dashboard, refreshed every ``--interval`` seconds until Ctrl-C (or
``--count`` screens): cells (alive, state, policy, episodes, last outcome, steps/s, spool),
episodes/s, success rates, learner state and loss, store size, open operator requests (see
:mod:`telemetry.dashboard`; actors show frames and steps/s only with ``--telemetry``).

``--experiment DIR`` (with or without ``--watch``): the progress of the ``autoil experiment`` grid
in DIR (its runner's ``DIR/progress.json``), and whether its runner still runs.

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
from pathlib import Path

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
    p.add_argument("--watch", action="store_true", help="live dashboard until Ctrl-C")
    p.add_argument("--interval", type=float, default=2.0, help="--watch: seconds per refresh")
    p.add_argument("--count", type=int, default=0, help="--watch: stop after N screens (0: never)")
    p.add_argument(
        "--experiment",
        type=Path,
        metavar="DIR",
        help="show the progress of the grid in DIR (autoil experiment: cells done, "
        "running with their stage, queued, failed, ETA) instead of the bus",
    )
    add_bus_flags(p)
    return p


def experiment_status(args: argparse.Namespace) -> int:
    """``--experiment DIR`` (``--watch``: every ``--interval``): the grid's progress.json."""
    from autoil.experiment.runner import progress_line

    path, shown = args.experiment / "progress.json", 0
    while True:
        try:
            p = json.loads(path.read_text())
        except (OSError, ValueError):
            print(
                f"autoil status: {args.experiment} has no progress.json (not an experiment "
                "directory, or its runner has not started)",
                file=sys.stderr,
            )
            return 1
        age = time.time() - float(p.get("updated_unix", 0))
        alive = _pid_alive(int(p.get("pid", 0)))
        line = progress_line(p) + f" (updated {age:.0f} s ago)"
        if not alive and len(p["done"]) < p["cells"]:
            line += (
                f"; its runner (pid {p.get('pid')}) is not running: continue with autoil "
                f"experiment GRID --out {args.experiment} --resume"
            )
        print(line, flush=True)
        shown += 1
        if not args.watch or (args.count and shown >= args.count):
            return 0
        time.sleep(args.interval)


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def success_alarms(bus: Bus, timeout_s: float) -> list[dict]:
    """Active stationarity alarms of every success service (one query, empty when none)."""
    out = []
    for key, payload in bus.query_all(bus.keys.success_status_all(), None, timeout_s):
        try:
            status = codec.decode(payload, SuccessStatus)
        except MessageError as exc:
            bus.count_error(exc.code, key, str(exc))
            continue
        out += [
            {
                "service": status.node_id,
                "scope": f"{a.scope}:{a.scope_id}",
                "policy_version": a.policy_version,
                "baseline": f"{a.baseline_successes}/{a.baseline_n}",
                "recent": f"{a.recent_successes}/{a.recent_n}",
                "z": round(a.z, 2),
            }
            for a in status.alarms
        ]
    return out


def doing(m: Member) -> str:
    """What a member is at, from its heartbeat: a joined cell's trial, a fleet recipe's stage
    and progress, a learner's policy."""
    info = m.info
    if info.get("trial"):
        return f"trial {info['trial']}"
    if info.get("stage"):
        return f"stage {info['stage']} {info.get('progress', '')} trials".rstrip()
    if m.role == "learner" and info.get("policy"):
        return f"policy {info['policy']}"
    return ""


def render(members: list[Member]) -> str:
    lines = [f"{'ROLE':<10} {'ID':<36} {'HEARTBEAT':<18} {'TICK AGE':>9}  DOING"]
    for m in members:
        age = f"{m.tick_age_s:.2f}s" if m.tick_age_s is not None else "-"
        state = "HUNG" if m.hung else m.heartbeat
        lines.append(f"{m.role:<10} {m.id:<36} {state:<18} {age:>9}  {doing(m)}".rstrip())
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.experiment is not None:
        return experiment_status(args)
    setup_logging(args.verbose - 1)
    try:
        cfg = resolve(args).bus
    except ConfigError as exc:
        print(f"autoil status: {exc}", file=sys.stderr)
        return 2
    if args.mode is None and cfg.mode == "peer":
        cfg = replace(cfg, mode="client")
    if args.watch:
        return watch(cfg, args)
    try:
        with Bus(cfg, "status", f"status-{os.getpid()}") as bus:
            time.sleep(args.wait)
            members = survey(bus, timeout_s=args.timeout)
            alarms = (
                success_alarms(bus, args.timeout)
                if any(m.role == "success" for m in members)
                else []
            )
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
        print(
            json.dumps(
                [
                    dict(m.to_json(), **({"alarms": alarms} if m.role == "success" else {}))
                    for m in members
                ]
            )
        )
        return 0
    print(render(members))
    for a in alarms:
        print(
            f"DRIFT ALARM ({a['service']}): {a['scope']} policy {a['policy_version']}: success "
            f"{a['baseline']} earlier -> {a['recent']} recently (z={a['z']})"
        )
    return 0


def operator_requests(bus: Bus, timeout_s: float) -> list:
    """Open operator requests of every reset service (empty when none answers)."""
    from bus.messages import OperatorQueue

    out = []
    for key, payload in bus.query_all(bus.keys.operator_queue(), None, timeout_s):
        try:
            out += list(codec.decode(payload, OperatorQueue).requests)
        except MessageError as exc:
            bus.count_error(exc.code, key, str(exc))
    return out


def watch(cfg: object, args: argparse.Namespace) -> int:
    """The ``--watch`` loop: one screen per ``--interval``; clears the terminal when it is one."""
    from bus.flags import stop_on_signals
    from telemetry.dashboard import FleetWatch, render

    stop, view, shown = stop_on_signals(), FleetWatch(), 0
    clear = "\x1b[H\x1b[2J" if sys.stdout.isatty() else ""
    try:
        with Bus(cfg, "status", f"status-{os.getpid()}") as bus:
            view.attach(bus)
            time.sleep(args.wait)
            while not stop.is_set():
                members = survey(bus, timeout_s=min(args.timeout, args.interval))
                requests = (
                    operator_requests(bus, args.timeout)
                    if any(m.role == "reset" for m in members)
                    else []
                )
                print(clear + render(view, members, requests, cfg.fleet), flush=True)
                shown += 1
                if args.count and shown >= args.count:
                    break
                print("", flush=True)
                stop.wait(args.interval)
    except BusError as exc:
        print(f"autoil status: {exc}", file=sys.stderr)
        return 1
    return 0
