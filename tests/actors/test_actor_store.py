"""Demos and actors streaming into a real ``autoil store`` over loopback Zenoh; a store that is
down for 20 s in the middle loses nothing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import REPO, Procs, free_port


def listed(root: Path) -> list[dict]:
    out = subprocess.run([sys.executable, "-m", "autoil.cli", "episodes", "list", "--root",
                          str(root), "--json"], cwd=REPO, text=True, capture_output=True,
                         timeout=60)  # fmt: skip
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.5)
    return False


def test_store_down_for_20s_loses_nothing(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    root = tmp_path / "store"
    store = procs.start("-m", "autoil.cli", "store", "--root", str(root), "--listen", ep,
                        wait_for="serving")  # fmt: skip
    demo = subprocess.Popen(
        [sys.executable, "-m", "autoil.cli", "demo", "--env", "Lift", "--episodes", "10",
         "--connect", ep, "--spool", str(tmp_path / "spool"), "--cell", "demo-0"],
        cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    try:
        assert wait_for(lambda: len(listed(root)) >= 2, 120), "no episode committed"
        store.send_signal(signal.SIGKILL)
        store.wait(10)
        time.sleep(20)  # the demo keeps collecting into its spool meanwhile
        procs.start("-m", "autoil.cli", "store", "--root", str(root), "--listen", ep,
                    wait_for="serving")  # fmt: skip
        stdout, stderr = demo.communicate(timeout=240)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert demo.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    rows = listed(root)
    ids = [r["episode_id"] for r in rows]
    assert sorted(ids) == sorted(summary["episode_ids"]) and len(set(ids)) == 10
    assert all(r["source"] == "human" for r in rows)
    verify = subprocess.run([sys.executable, "-m", "autoil.cli", "episodes", "verify", "--root",
                             str(root)], cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_actor_streams_to_the_store(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    root = tmp_path / "store"
    procs.start("-m", "autoil.cli", "store", "--root", str(root), "--listen", ep, wait_for="serving")
    out = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "actor", "--cell", "cell-7", "--env", "Lift",
         "--episodes", "3", "--connect", ep, "--spool", str(tmp_path / "spool")],
        cwd=REPO, text=True, capture_output=True, timeout=240,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    rows = listed(root)
    assert len(rows) == 3 and {r["cell"] for r in rows} == {"cell-7"}
    assert [r["seed"] for r in sorted(rows, key=lambda r: r["committed_unix_ns"])] == [0, 1, 2]


def test_full_spool_stops_collection_with_a_clear_message(tmp_path: Path) -> None:
    spool = tmp_path / "spool"
    out = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "demo", "--env", "Lift", "--episodes", "20",
         "--connect", f"tcp/127.0.0.1:{free_port()}", "--spool", str(spool),
         "--spool-max-bytes", "150000"],
        cwd=REPO, text=True, capture_output=True, timeout=240,
    )  # fmt: skip
    assert out.returncode == 4, out.stderr[-2000:]
    assert "collection stopped" in out.stderr and "is full" in out.stderr
    assert "--spool-max-bytes" in out.stderr
    chunks = list((spool / "episodes").glob("*/*.chunk"))
    assert chunks and not list(spool.rglob("*.tmp"))  # what was spooled is intact
