"""Demos and actors streaming into a real ``autoil store`` over loopback Zenoh; a store that is
killed in the middle and stays down while episodes pile up in the spool loses nothing (for 20 s
and 10 episodes in ``make test-long``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, Procs, free_port


def listed(root: Path) -> list[dict]:
    out = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "episodes", "list", "--root", str(root), "--json"],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=60,
    )
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return False


SHORT = ("--max-steps", "25", "--chunk-steps", "10")
"""Short demos: what these tests check is delivery, not the demonstration, and a 25-step episode
in 10-step chunks spools, streams and commits like a full one (several chunks, a final one) at
less than half the simulator time of the scripted operator's ~70 steps."""


def sealed_in_spool(spool: Path) -> int:
    """Episodes the demo finished and still keeps (sealed: final chunk on disk, not committed)."""
    return len(list((spool / "episodes").glob("*/*.final.chunk")))


@pytest.mark.parametrize(
    ("episodes", "down_s"), [(5, 0.0), pytest.param(10, 20.0, marks=pytest.mark.long)]
)
def test_store_down_loses_nothing(
    procs: Procs, tmp_path: Path, episodes: int, down_s: float
) -> None:
    """The store is killed after 2 commits and restarted only once 2 more episodes are sealed in
    the spool (and ``down_s`` has passed)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    root, spool = tmp_path / "store", tmp_path / "spool"
    store = procs.store(str(root), ep)
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "demo",
            "--env",
            "Lift",
            "--episodes",
            str(episodes),
            "--connect",
            ep,
            "--spool",
            str(spool),
            "--cell",
            "demo-0",
            *SHORT,
        ],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        committed = lambda: len(list(root.glob("episodes/*/*.mcap")))  # noqa: E731
        assert wait_for(lambda: committed() >= 2, 120), "no episode committed"
        store.send_signal(signal.SIGKILL)
        store.wait(10)
        down_until = time.monotonic() + down_s
        # the demo keeps collecting into its spool meanwhile
        assert wait_for(
            lambda: sealed_in_spool(spool) >= 2 and time.monotonic() >= down_until, 120 + down_s
        ), "the demo did not go on collecting into its spool"
        procs.store(str(root), ep)
        stdout, stderr = demo.communicate(timeout=240)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert demo.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    rows = listed(root)
    ids = [r["episode_id"] for r in rows]
    assert sorted(ids) == sorted(summary["episode_ids"]) and len(set(ids)) == episodes
    assert all(r["source"] == "human" for r in rows)
    verify = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "episodes", "verify", "--root", str(root)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_actor_streams_to_the_store(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    root = tmp_path / "store"
    procs.store(str(root), ep)
    out = subprocess.run(  # short episodes in several chunks, like SHORT
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "actor",
            "--cell",
            "cell-7",
            "--env",
            "Lift",
            "--episodes",
            "3",
            "--connect",
            ep,
            "--spool",
            str(tmp_path / "spool"),
            "--set",
            "actor.horizon=25",
            "--set",
            "actor.chunk_steps=10",
        ],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = listed(root)
    assert len(rows) == 3 and {r["cell"] for r in rows} == {"cell-7"}
    assert [r["seed"] for r in sorted(rows, key=lambda r: r["committed_unix_ns"])] == [0, 1, 2]


def test_full_spool_stops_collection_with_a_clear_message(tmp_path: Path) -> None:
    """The limit holds one 10-step chunk (~6 kB) but not two: the first chunk is spooled, the
    second does not fit, so collection stops 20 steps into the first episode."""
    spool = tmp_path / "spool"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "demo",
            "--env",
            "Lift",
            "--episodes",
            "20",
            "--connect",
            f"tcp/127.0.0.1:{free_port()}",
            "--spool",
            str(spool),
            "--chunk-steps",
            "10",
            "--spool-max-bytes",
            "10000",
        ],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=240,
    )
    assert out.returncode == 4, out.stderr[-2000:]
    assert "collection stopped" in out.stderr and "is full" in out.stderr
    assert "--spool-max-bytes" in out.stderr
    chunks = list((spool / "episodes").glob("*/*.chunk"))
    assert chunks and not list(spool.rglob("*.tmp"))  # what was spooled is intact
