"""``autoil store`` as a real process: kill -9 mid-ingest and restart, and SIGSTOP/SIGCONT.

Clients behave like actors: they keep every episode until it is acknowledged ``committed`` and
resend everything on any error. Afterwards every acknowledged episode must be present exactly
once and readable, no ``.partial`` indexed, leftovers quarantined, and every episode committed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from autoil.commands.episodes_cmd import main as episodes_main
from bus.errors import BusError
from bus.messages import EpisodeQuery
from bus.session import Bus
from episodes import store_client as sc
from episodes.format import read_episode
from episodes.synthetic import synthetic_episode
from replay_store.index import Index
from tests.replay_store.conftest import client_config, free_port, wait_for_store

REPO = Path(__file__).resolve().parents[2]


def start_store(root: Path, port: int, fleet: str, log: Path) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(root),
        "--fleet",
        fleet,
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--set",
        "bus.heartbeat_interval_s=0.2",
    ]
    with open(log, "ab") as f:
        return subprocess.Popen(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT)


class Actors:
    """Worker threads that each ingest their episodes, retrying until ``committed``."""

    def __init__(self, bus: Bus, n_workers: int, per_worker: int, n_steps: int = 20):
        self.bus = bus
        self.lock = threading.Lock()
        self.committed: list[str] = []
        self.episodes = {
            f"w{w}-ep{i}": synthetic_episode(f"w{w}-ep{i}", n_steps, seed=w * 100 + i)
            for w in range(n_workers)
            for i in range(per_worker)
        }
        self.threads = [
            threading.Thread(target=self._work, args=(w, per_worker), daemon=True)
            for w in range(n_workers)
        ]
        for t in self.threads:
            t.start()

    def _work(self, w: int, per_worker: int) -> None:
        for i in range(per_worker):
            ep = self.episodes[f"w{w}-ep{i}"]
            while True:
                try:
                    ack = sc.send_episode(self.bus, ep, steps_per_chunk=5, timeout_s=1.0)
                except BusError:
                    time.sleep(0.1)
                    continue
                assert ack.status == "committed", ack
                with self.lock:
                    self.committed.append(ep.meta.episode_id)
                break

    def n_committed(self) -> int:
        with self.lock:
            return len(self.committed)

    def wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.n_committed() < n:
            assert time.monotonic() < deadline, f"only {self.n_committed()} committed"
            time.sleep(0.01)

    def join(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for t in self.threads:
            t.join(max(0.1, deadline - time.monotonic()))
        assert not any(t.is_alive() for t in self.threads), f"{self.n_committed()} committed"


def assert_store_holds(root: Path, actors: Actors, ids: set[str]) -> None:
    """Each id is indexed once, its one file readable and equal to what was sent."""
    with Index(root / "index.sqlite") as index:
        rows, total = index.query(EpisodeQuery(limit=10_000))
    indexed = [r["episode_id"] for r in rows]
    assert len(indexed) == len(set(indexed)) == total
    assert ids <= set(indexed)
    assert not any(r["path"].endswith(".partial") for r in rows)
    files = {p.stem: p for p in (root / "episodes").rglob("*.mcap")}
    assert len(list((root / "episodes").rglob("*.mcap"))) == len(files)
    for eid in ids:
        assert read_episode(files[eid]).meta == actors.episodes[eid].meta


def test_kill_9_mid_ingest_then_restart(tmp_path: Path) -> None:
    port, root, log = free_port(), tmp_path / "store", tmp_path / "store.log"
    fleet = f"crash{port}"
    proc = start_store(root, port, fleet, log)
    try:
        with Bus(client_config(port, fleet), "test", "actors") as bus:
            wait_for_store(bus, 20)
            actors = Actors(bus, n_workers=4, per_worker=10)
            actors.wait_for(8, 30)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            with actors.lock:
                acked = set(actors.committed)
            assert_store_holds(root, actors, acked)  # durable before the ack
            leftover = root / "episodes" / "Lift" / "w9-ep9.mcap.partial"
            leftover.write_bytes(b"torn write")
            proc = start_store(root, port, fleet, log)
            actors.join(45)
            assert sorted(actors.committed) == sorted(actors.episodes)
            assert_store_holds(root, actors, set(actors.episodes))
            assert (root / "quarantine" / "episodes" / "Lift" / "w9-ep9.mcap.partial").exists()
            assert not list((root / "episodes").rglob("*.partial"))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert episodes_main(["verify", "--root", str(root)]) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_sigstop_loses_nothing(tmp_path: Path) -> None:
    port, root, log = free_port(), tmp_path / "store", tmp_path / "store.log"
    fleet = f"stop{port}"
    proc = start_store(root, port, fleet, log)
    try:
        with Bus(client_config(port, fleet), "test", "actors") as bus:
            wait_for_store(bus, 20)
            actors = Actors(bus, n_workers=2, per_worker=8)
            actors.wait_for(3, 30)
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(3.0)
            stalled = actors.n_committed()
            os.kill(proc.pid, signal.SIGCONT)
            actors.join(30)
            assert stalled < len(actors.episodes)
            assert sorted(actors.committed) == sorted(actors.episodes)
            assert_store_holds(root, actors, set(actors.episodes))
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        proc.wait(10)
