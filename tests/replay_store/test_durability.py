"""Store durability on real files: new directories fsynced in their parents, start-up that
quarantines only invalid files (transient read errors are retried, then reported and left), and
one store per root (the root's lock, also across processes and after a SIGKILL)."""

from __future__ import annotations

import builtins
import errno
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus.config import BusConfig, free_port
from bus.session import Bus
from episodes import store_client as sc
from episodes.format import write_episode
from episodes.synthetic import synthetic_episode
from replay_store.config import Layout, StoreConfig
from replay_store.durable import StoreLock, StoreLocked
from replay_store.index import Index
from replay_store.rebuild import reindex, startup_scan
from replay_store.service import StoreService
from tests.replay_store.test_service import safetensors_bytes

REPO = Path(__file__).resolve().parents[2]


class FsyncLog:
    """Records every os.fsync: (path of the fd, whether it is a directory, paths that existed)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, watch: list[Path]):
        self.calls: list[tuple[Path, bool, frozenset[Path]]] = []
        self.watch = watch
        real = os.fsync

        def fsync(fd: int) -> None:
            path = Path(os.readlink(f"/proc/self/fd/{fd}"))
            existing = frozenset(p for p in self.watch if p.exists())
            self.calls.append((path, path.is_dir(), existing))
            real(fd)

        monkeypatch.setattr(os, "fsync", fsync)

    def dir_synced_with(self, directory: Path, child: Path) -> bool:
        """Was ``directory`` fsynced at a moment when ``child`` (a new name in it) existed?"""
        return any(p == directory and d and child in seen for p, d, seen in self.calls)


def test_commit_fsyncs_new_task_and_policy_dirs_in_their_parents(
    store_factory,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = store_factory()
    root = s.root.resolve()
    task_dir, policy_dir = root / "episodes" / "Square", root / "checkpoints" / "newpol"
    log = FsyncLog(monkeypatch, [task_dir, task_dir / "ep-sq.mcap", policy_dir])
    ep = synthetic_episode("ep-sq", 12, task="Square")
    assert sc.send_episode(s.client, ep, steps_per_chunk=5).status == "committed"
    assert log.dir_synced_with(root / "episodes", task_dir), log.calls  # the new dir's name
    assert log.dir_synced_with(task_dir, task_dir / "ep-sq.mcap"), log.calls  # the file's name
    assert sc.put_checkpoint(s.client, "newpol.v1", safetensors_bytes(100), "{}").detail == "stored"
    assert log.dir_synced_with(root / "checkpoints", policy_dir), log.calls
    # a second episode of a known task creates no directory: no fsync of episodes/ again
    n_before = sum(1 for p, _, _ in log.calls if p == root / "episodes")
    assert (
        sc.send_episode(
            s.client, synthetic_episode("ep-sq2", 12, task="Square"), steps_per_chunk=5
        ).status
        == "committed"
    )
    assert sum(1 for p, _, _ in log.calls if p == root / "episodes") == n_before


def test_new_root_dirs_are_fsynced_in_their_parents(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = (tmp_path / "fresh").resolve()
    log = FsyncLog(monkeypatch, [root, root / "episodes", root / "quarantine"])
    with StoreLock(root):
        Layout(root).make_dirs()
    assert log.dir_synced_with(tmp_path.resolve(), root)
    assert log.dir_synced_with(root, root / "episodes")
    assert log.dir_synced_with(root, root / "quarantine")


class FlakyOpen:
    """``open`` that fails with EIO on ``target`` the first ``failures`` times (all if None)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, target: Path, failures: int | None):
        self.target, self.left, self.attempts = target.resolve(), failures, 0
        real = builtins.open

        def flaky(file, *args, **kwargs):
            if isinstance(file, (str, Path)) and Path(file).resolve() == self.target:
                self.attempts += 1
                if self.left is None or self.left > 0:
                    self.left = None if self.left is None else self.left - 1
                    raise OSError(errno.EIO, "Input/output error (injected)", str(file))
            return real(file, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", flaky)


def stray_episode(root: Path, eid: str) -> Path:
    """A finished episode file the index lacks (what a crash after the rename leaves)."""
    layout = Layout(root)
    path = layout.episode("Lift", eid)
    write_episode(path, synthetic_episode(eid, 10))
    return path


def test_transient_open_error_at_startup_is_retried_not_quarantined(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "store"
    path = stray_episode(root, "ep-flaky")
    garbage = root / "episodes" / "Lift" / "ep-bad.mcap"
    garbage.write_bytes(b"not an mcap file")
    flaky = FlakyOpen(monkeypatch, path, failures=2)
    port = free_port()
    with Bus(
        BusConfig(listen=(f"tcp/127.0.0.1:{port}",), fleet=f"t{port}"), "store", "store-0"
    ) as bus:
        service = StoreService(StoreConfig(root=str(root)), bus)
        try:
            service.start()  # the real start-up scan, default retries
            assert flaky.attempts >= 3 and flaky.left == 0
            assert service.index.episode("ep-flaky") is not None
            assert service.index.episode("ep-bad") is None
        finally:
            service.telemetry.close()  # run() would close it; this test only starts the store
            bus.close()
            service.close()
    assert (
        path.exists() and not (root / "quarantine" / "episodes" / "Lift" / "ep-flaky.mcap").exists()
    )
    assert (root / "quarantine" / "episodes" / "Lift" / "ep-bad.mcap").exists()  # invalid: moved


def test_persistent_open_error_is_reported_and_left_in_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "store"
    path = stray_episode(root, "ep-eio")
    layout = Layout(root)
    flaky = FlakyOpen(monkeypatch, path, failures=None)
    with StoreLock(root), Index(layout.index_path) as index:
        report = startup_scan(layout, index, read_attempts=3, backoff_s=0.01)
        assert index.episode("ep-eio") is None
    assert flaky.attempts == 3
    assert report.unreadable == ["episodes/Lift/ep-eio.mcap"] and report.quarantined == []
    assert any(
        "cannot be read after 3 attempts" in p and "Input/output error" in p
        for p in report.problems
    )
    assert path.exists() and not list((root / "quarantine").rglob("*.mcap"))
    monkeypatch.undo()  # the disk is well again: the next scan indexes it
    with StoreLock(root), Index(layout.index_path) as index:
        assert startup_scan(layout, index).episodes == 1
        assert index.episode("ep-eio") is not None


def test_second_store_on_one_root_is_refused(store_factory) -> None:
    s = store_factory()
    me = f"pid {os.getpid()} on host {socket.gethostname()}"
    with pytest.raises(StoreLocked) as info:
        StoreLock(s.root)
    assert str(s.root) in str(info.value) and me in str(info.value)
    with pytest.raises(StoreLocked):
        reindex(s.root)  # a reindex under a running store is refused too
    port = free_port()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "store",
            "--root",
            str(s.root),
            "--fleet",
            f"t{port}",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    text = out.stdout + out.stderr
    assert out.returncode == 2, text
    assert "in use by another store" in text and str(s.root) in text and me in text, text
    assert "serving" not in text
    s.service.lock.release()  # what the first store's close() does last: the root is free
    StoreLock(s.root).release()


def test_lock_is_released_when_the_store_process_dies(tmp_path: Path) -> None:
    root, port = tmp_path / "store", free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "store",
            "--root",
            str(root),
            "--fleet",
            f"t{port}",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        lock_file, deadline = root / "store.lock", time.monotonic() + 120
        while not (lock_file.exists() and f"pid {proc.pid} " in lock_file.read_text()):
            assert proc.poll() is None, "the store exited"
            assert time.monotonic() < deadline, "the store never took its lock"
            time.sleep(0.05)
        with pytest.raises(StoreLocked, match=f"pid {proc.pid} "):
            StoreLock(root)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        with StoreLock(root) as lock:  # the kernel released it with the process
            assert lock.held
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
