"""A fleet spread over namespace hosts (tests/multihost/netns.py): which process runs where, with
which bus flags, and how to read the result back. Used by test_netns_fleet.py and by
``bench/scaling.py``.

Hosts: ``router`` (autoil router), ``store`` (autoil store + autoil success), and one host per
actor. Two transports: ``tls`` (broker_cfg/lan-secure-*.json5 with secrets made by
broker_cfg/make_fleet_secrets.py: TLS, user/password, access control) and ``tcp``
(broker_cfg/lan-router.json5 / lan-client.json5 plus ``--connect``).

What an actor host runs is one function, :data:`COLLECTORS`: ``actor`` (``autoil actor
--policy scripted``). The recipe across hosts (``autoil run CONFIG --connect ...``, its own cells
and reset services) is ``test_netns_recipe.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tests.multihost.netns import Host, NetnsLan

REPO = Path(__file__).resolve().parents[2]
PORT = 7447


def child_env() -> dict[str, str]:
    return dict(
        os.environ,
        PYTHONPATH=str(REPO),
        PYTHONUNBUFFERED="1",
        OMP_NUM_THREADS="1",
        LP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
    )


def autoil(*args: str) -> list[str]:
    return [sys.executable, "-m", "autoil.cli", *args]


@dataclass
class Transport:
    """Bus flags per role for one way of joining the router."""

    name: str
    router_flags: list[str]
    client_flags: Callable[[str], list[str]]
    """role -> flags of a client process of that role."""

    def cell_flags(self, cell: str) -> list[str]:
        """Flags of the actor of ``cell``: its own identity (tls)."""
        return self.client_flags(f"actor-{cell}")


CELL_IDENTITIES = ("cell-a", "cell-b", "cell-c", "cell-x", "cell-0", "cell-1")
"""The cells of the multi-host tests: on a ``tls`` fleet each joins under its own identity (user
``actor-CELL``; there is no shared actor credential), which the router lets use only its own
cell's keys (the recipe's local cells are cell-0, cell-1)."""


def make_transport(name: str, lan: NetnsLan, secrets_dir: Path) -> Transport:
    router_ip = lan["router"].ip
    if name == "tls":
        cells = [a for cell in CELL_IDENTITIES for a in ("--cell", cell)]
        res = subprocess.run(
            [
                sys.executable,
                str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
                "--out",
                str(secrets_dir),
                "--host",
                router_ip,
                *cells,
            ],
            capture_output=True,
            text=True,
        )
        if res.returncode != 0:
            raise RuntimeError(res.stderr)
        return Transport(
            name,
            ["--config", str(secrets_dir / "router.json5")],
            lambda role: ["--config", str(secrets_dir / f"client-{role}.json5")],
        )
    lan_client = str(REPO / "broker_cfg" / "lan-client.json5")
    return Transport(
        name,
        ["--config", str(REPO / "broker_cfg" / "lan-router.json5")],
        lambda role: ["--config", lan_client, "--connect", f"tcp/{router_ip}:{PORT}"],
    )


def actor_collector(
    cell: str, episodes: int, seed: int, spool: Path, flags: list[str]
) -> list[str]:
    """The scripted Lift demonstrator as one cell (low-dim observations)."""
    return autoil(
        "actor",
        "--cell",
        cell,
        "--env",
        "Lift",
        "--policy",
        "scripted",
        "--episodes",
        str(episodes),
        "--seed",
        str(seed),
        "--spool",
        str(spool),
        *flags,
    )


COLLECTORS: dict[str, Callable[[str, int, int, Path, list[str]], list[str]]] = {
    "actor": actor_collector,
}


@dataclass
class Fleet:
    """The processes of one run; ``stop()`` ends each by its own pid."""

    lan: NetnsLan
    transport: Transport
    work: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def log(self, name: str) -> Path:
        return self.work / f"{name}.log"

    def start(
        self,
        name: str,
        host: Host,
        argv: list[str],
        ready: str | None = None,
        timeout_s: float = 60.0,
    ) -> subprocess.Popen:
        proc = host.popen(argv, self.log(name), env=child_env(), cwd=REPO)
        self.procs[name] = proc
        if ready is not None:
            self.wait_for(name, ready, timeout_s)
        return proc

    def wait_for(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log(name).read_text():
                return
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"{name} never printed {text!r}:\n{self.tail(name)}")

    def tail(self, name: str, n: int = 3000) -> str:
        return self.log(name).read_text()[-n:]

    def start_services(self, success: bool = True) -> Path:
        """Router, store (and success) on their hosts; returns the store root."""
        t = self.transport
        self.start("router", self.lan["router"], autoil("router", *t.router_flags), "listening")
        root = self.work / "store"
        pub = self.work / "secrets" / "checkpoint-signing.pub"  # tls: the store keeps only signed
        keyed = ["--set", f'store.checkpoint_public_key="{pub}"'] if t.name == "tls" else []
        self.start(
            "store",
            self.lan["store"],
            autoil("store", "--root", str(root), *t.client_flags("store"), *keyed),
            "serving",
        )
        if success:
            self.start(
                "success",
                self.lan["store"],
                autoil("success", *t.client_flags("success")),
                "tagging",
            )
        return root

    def start_collector(
        self, host: str, cell: str, episodes: int, seed: int, kind: str = "actor"
    ) -> subprocess.Popen:
        argv = COLLECTORS[kind](
            cell, episodes, seed, self.work / f"spool-{cell}", self.transport.cell_flags(cell)
        )
        return self.start(cell, self.lan[host], argv)

    def episodes_reported(self, cell: str) -> list[str]:
        """Episode ids the actor of ``cell`` printed as collected."""
        out = []
        for line in self.log(cell).read_text().splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[0] == f"{cell}:" and parts[1] == "episode":
                out.append(parts[3])
        return out

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def store_listing(root: Path) -> list[dict]:
    """``autoil episodes list --json`` of a store root (read offline)."""
    res = subprocess.run(
        autoil("episodes", "list", "--root", str(root), "--json"),
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]


def store_verify(root: Path) -> str:
    res = subprocess.run(
        autoil("episodes", "verify", "--root", str(root)),
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout
