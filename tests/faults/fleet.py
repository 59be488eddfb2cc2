"""Parts of the fault cases: store processes, an in-process actor side (real spool + deliverer),
and the exactly-once check of a store root."""

from __future__ import annotations

import collections
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from actors.delivery import Deliverer, DeliverySink
from actors.spool import Spool, SpoolFull
from bus.config import BusConfig
from bus.messages import EpisodeQuery
from bus.session import Bus
from episodes import store_client as sc
from episodes.format import Episode, read_episode
from episodes.synthetic import synthetic_episode
from replay_store.index import Index
from tests.conftest import REPO, Procs, free_port


def secure_router(tmp_path: Path, procs: Procs, fleet: str, *secrets_args: str) -> Path:
    """Secrets from broker_cfg/make_fleet_secrets.py (``secrets_args``: its cell flags) and
    ``autoil router`` on them, bound to loopback, once it listens; returns the secrets folder."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make certificates")
    out, port = tmp_path / "secrets", free_port()
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
            *("--out", str(out), "--host", "127.0.0.1", "--port", str(port), *secrets_args),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    text = (out / "router.json5").read_text().replace("tls/0.0.0.0:", "tls/127.0.0.1:")
    (out / "router-loopback.json5").write_text(text)
    config = str(out / "router-loopback.json5")
    procs.start(
        "-m",
        "autoil.cli",
        "router",
        "--config",
        config,
        "--fleet",
        fleet,
        wait_for="listening",
        timeout_s=20,
    )
    return out


def start_store(
    root: Path, endpoint: str, fleet: str, log: Path, *extra: str, listen: bool = True
) -> subprocess.Popen:
    """``autoil store`` as a process, listening on (or connecting to) ``endpoint``."""
    flag = "--listen" if listen else "--connect"
    cmd = [
        sys.executable,
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(root),
        "--fleet",
        fleet,
        flag,
        endpoint,
        "--set",
        "bus.heartbeat_interval_s=0.2",
        *extra,
    ]
    with open(log, "ab") as f:
        return subprocess.Popen(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT)


def start_router(endpoint: str, fleet: str, log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "autoil.cli", "router", "--listen", endpoint, "--fleet", fleet]
    with open(log, "ab") as f:
        return subprocess.Popen(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT)


class ActorSide:
    """What an actor does with episodes, in this process: spool durably, deliver, keep until
    acknowledged. ``produce`` runs on a thread and stops (with ``spool_full`` set) on SpoolFull,
    like an actor's control loop."""

    def __init__(
        self,
        cfg: BusConfig,
        spool_dir: Path,
        name: str,
        *,
        spool_max_bytes: int = 2**30,
        timeout_s: float = 2.0,
    ):
        self.bus = Bus(cfg, "actor", name)
        self.spool = Spool(spool_dir, max_bytes=spool_max_bytes)
        self.deliverer = Deliverer(
            self.bus, self.spool, timeout_s=timeout_s, backoff_max_s=1.0, idle_poll_s=0.2
        )
        self.deliverer.start()
        self.sink = DeliverySink(self.spool, self.deliverer)
        self.episodes: dict[str, Episode] = {}
        self.spool_full = 0
        self.max_backlog = 0
        self.lock = threading.Lock()

    def submit(self, ep: Episode, steps_per_chunk: int = 5) -> bool:
        try:
            self.sink.submit(sc.episode_chunks(ep, steps_per_chunk))
        except SpoolFull:
            self.spool_full += 1
            return False
        with self.lock:
            self.episodes[ep.meta.episode_id] = ep
        self.max_backlog = max(self.max_backlog, len(self.spool.pending()))
        return True

    def produce(
        self,
        prefix: str,
        n: int,
        *,
        n_steps: int = 20,
        period_s: float = 0.0,
        images: tuple[str, ...] = (),
        retry_full_s: float = 0.2,
    ) -> threading.Thread:
        """Submit ``n`` episodes on a thread; on SpoolFull wait (backpressure) and retry."""

        def run() -> None:
            for i in range(n):
                ep = synthetic_episode(
                    f"{prefix}-{i:03d}", n_steps, seed=hash(prefix) % 1000 + i, images=images
                )
                while not self.submit(ep):
                    time.sleep(retry_full_s)
                time.sleep(period_s)

        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    def acked(self) -> set[str]:
        """Episodes the store acknowledged ``committed`` (they left the spool)."""
        pending = set(self.spool.pending())
        with self.lock:
            return set(self.episodes) - pending

    def wait_all_acked(self, timeout_s: float) -> bool:
        return self.deliverer.wait_idle(timeout_s) and len(self.acked()) == len(self.episodes)

    def close(self) -> None:
        self.deliverer.stop()
        self.spool.close()
        self.bus.close()


def assert_exactly_once(root: Path, episodes: dict[str, Episode], ids: set[str]) -> int:
    """Each id is indexed once, has one readable file equal to what was sent, no ``.partial``
    is indexed; returns how many of ``ids`` are present."""
    with Index(root / "index.sqlite") as index:
        rows, total = index.query(EpisodeQuery(limit=10_000))
    counts = collections.Counter(r["episode_id"] for r in rows)
    assert not [e for e, n in counts.items() if n > 1], f"duplicates: {counts.most_common(3)}"
    assert total == len(counts)
    assert not any(r["path"].endswith(".partial") for r in rows)
    files = collections.Counter(
        p.name.removesuffix(".mcap") for p in (root / "episodes").rglob("*.mcap")
    )
    assert max(files.values(), default=1) == 1
    missing = ids - set(counts)
    assert not missing, f"acknowledged but missing: {sorted(missing)[:5]}"
    paths = {r["episode_id"]: root / r["path"] for r in rows}
    for eid in ids:
        got = read_episode(paths[eid])
        assert got.meta == episodes[eid].meta, eid
        assert (got.steps.actions == episodes[eid].steps.actions).all(), eid
    return len(ids)


def wait_until(pred, timeout_s: float, what: str, step_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(step_s)


def log_text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def spawn(log: Path, *args: str) -> subprocess.Popen:
    """``python -m autoil.cli ARGS`` with its output appended to ``log``."""
    with open(log, "ab") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "autoil.cli", *args],
            cwd=REPO,
            stdout=f,
            stderr=subprocess.STDOUT,
        )


def wait_log(log: Path, text: str, timeout_s: float, after: int = 0) -> None:
    """Until ``text`` appears in ``log`` past byte ``after``."""
    wait_until(lambda: text in log_text(log)[after:], timeout_s, f"{text!r} in {log.name}", 0.2)
