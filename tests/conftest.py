"""Shared fixtures: free loopback ports, subprocess helpers for real autoil processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bus.config import free_port

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def port() -> int:
    return free_port()


class Procs:
    """Start Python subprocesses in the repo; all are killed at the end of the test."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, wait_for: str | None = None, timeout_s: float = 20.0) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
        proc = subprocess.Popen(
            [sys.executable, *args], cwd=REPO, env=env, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        self.procs.append(proc)
        if wait_for is not None:
            deadline = time.monotonic() + timeout_s
            seen = []
            while time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line and proc.poll() is not None:
                    break
                seen.append(line)
                if wait_for in line:
                    return proc
            raise AssertionError(f"{args} never printed {wait_for!r}: {''.join(seen)[-2000:]}")
        return proc

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
                p.kill()
            p.wait(timeout=10)
            if p.stdout:
                p.stdout.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    p = Procs()
    try:
        yield p
    finally:
        p.stop_all()
