"""Two real processes over loopback: peer to peer, through ``autoil router``; liveliness."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

from bus.config import BusConfig
from bus.liveness import survey
from bus.messages import Ok
from bus.session import Bus
from tests.conftest import REPO, Procs, free_port


def autoil(*args: str, timeout_s: float = 30) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "autoil.cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def status_json(endpoint: str) -> list[dict]:
    out = autoil("status", "--json", "--connect", endpoint)
    return json.loads(out.stdout) if out.stdout.strip() else []


def wait_until(pred, timeout_s: float, step_s: float = 0.2) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def exchange(bus: Bus, node: str) -> None:
    """Query the node's echo queryable and receive its events."""
    got = threading.Event()
    bus.subscribe(f"{bus.keys.root}/test/events/{node}", Ok, lambda _k, _m: got.set())
    reply = None
    deadline = time.monotonic() + 10
    while reply is None and time.monotonic() < deadline:
        try:
            reply = bus.query(f"{bus.keys.root}/test/echo/{node}", Ok(detail="hi"), Ok, 1.0)
        except Exception:
            time.sleep(0.2)
    assert reply == Ok(detail="echo:hi")
    assert got.wait(5), "no event from the other process"


def test_peer_to_peer(procs: Procs) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("-m", "tests.bus.node_proc", "n1", "serve", "--listen", ep, wait_for="ready")
    with Bus(BusConfig(connect=(ep,)), "test", "t1") as bus:
        exchange(bus, "n1")


def test_through_router_and_status(procs: Procs) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("-m", "autoil.cli", "router", "--listen", ep, wait_for="listening")
    procs.start(
        "-m",
        "tests.bus.node_proc",
        "n2",
        "serve",
        "--mode",
        "client",
        "--connect",
        ep,
        wait_for="ready",
    )
    with Bus(BusConfig(mode="client", connect=(ep,)), "test", "t2") as bus:
        exchange(bus, "n2")
    members = status_json(ep)
    roles = {(m["role"], m["id"]) for m in members}
    assert any(r == "router" for r, _ in roles), members
    assert ("testnode", "n2") in roles
    assert all(not m["hung"] for m in members), members


def test_killed_process_leaves_status(procs: Procs) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("-m", "autoil.cli", "router", "--listen", ep, wait_for="listening")
    node = procs.start(
        "-m", "tests.bus.node_proc", "n3", "serve", "--connect", ep, wait_for="ready"
    )
    assert wait_until(lambda: any(m["id"] == "n3" for m in status_json(ep)), 10)
    node.kill()
    t0 = time.monotonic()
    assert wait_until(lambda: not any(m["id"] == "n3" for m in status_json(ep)), 12)
    assert time.monotonic() - t0 < 12  # within the 10 s lease (killed: the link closes at once)


def test_hung_processes_are_flagged(procs: Procs) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("-m", "autoil.cli", "router", "--listen", ep, wait_for="listening")
    procs.start("-m", "tests.bus.node_proc", "stuck", "hang", "--connect", ep, wait_for="ready")
    frozen = procs.start(
        "-m", "tests.bus.node_proc", "frozen", "serve", "--connect", ep, wait_for="ready"
    )
    healthy = procs.start(
        "-m", "tests.bus.node_proc", "fine", "serve", "--connect", ep, wait_for="ready"
    )
    assert healthy.poll() is None
    time.sleep(1.0)
    os.kill(frozen.pid, signal.SIGSTOP)  # token lives until the lease; nothing answers

    def flagged() -> bool:
        by_id = {m["id"]: m for m in status_json(ep)}
        return (
            by_id.get("stuck", {}).get("heartbeat") == "stalled"
            and by_id.get("frozen", {}).get("heartbeat") == "silent"
            and by_id.get("fine", {}).get("hung") is False
        )

    assert wait_until(flagged, 15), status_json(ep)
    by_id = {m["id"]: m for m in status_json(ep)}
    assert by_id["stuck"]["hung"] and by_id["frozen"]["hung"]


def test_status_with_nobody_reachable_fails() -> None:
    out = autoil("status", "--json", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert out.returncode == 1
    assert "nobody reachable" in out.stderr
    assert json.loads(out.stdout) == []


def test_survey_in_process() -> None:
    port = free_port()
    with (
        Bus(BusConfig(listen=(f"tcp/127.0.0.1:{port}",)), "a", "x") as a,
        Bus(BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), "b", "y") as b,
    ):
        from bus.liveness import Heartbeat

        hb = Heartbeat(a)
        time.sleep(0.5)
        members = survey(b)
        hb.stop()
    assert [(m.role, m.id, m.heartbeat) for m in members] == [("a", "x", "ok")]
