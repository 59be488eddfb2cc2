"""Shared fixtures: free loopback ports, subprocess helpers for real autoil processes, and the
session-wide check that no test leaves processes, threads or Zenoh sessions behind for the next."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

# Before anything imports torch, here and in every process a test starts (they inherit it): two
# workers on two cores, each with torch's spinning thread pool, wasted most of their CPU
# (autoil/cli.py sets the same for every autoil command).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# ... and one torch thread by default (a test or config that asks for more still gets them): with
# two workers already on two cores a second thread only adds synchronisation (measured: the
# learner and policy test files took 93 CPU-s with torch's default of two threads, 75 with one).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import zenoh

from bus.config import free_port

REPO = Path(__file__).resolve().parents[1]

# the reliability recorder (RELIABILITY.md): fixtures for every suite that records
from tests.faults.recorder import fault_session, record, record_failure  # noqa: E402, F401


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    record_failure(report)


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    """Poll ``cond`` until it holds; fail naming ``what`` at the deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


def readline_by(proc: subprocess.Popen, deadline: float) -> str:
    """The next line ``proc`` prints, or "" at EOF or once the monotonic ``deadline`` passes:
    a process still silent at the deadline is killed, which ends the read (a ``select`` on the
    pipe cannot do it: the text wrapper may already hold the next lines in its buffer)."""
    left = deadline - time.monotonic()
    if left <= 0:
        return ""
    timer = threading.Timer(left, proc.kill)
    timer.start()
    try:
        line = proc.stdout.readline()
    finally:
        timer.cancel()
        timer.join()
    return line if time.monotonic() < deadline else ""


def read_until(
    proc: subprocess.Popen, text: str, timeout_s: float, seen: list[str] | None = None
) -> bool:
    """Read ``proc``'s lines (into ``seen``) until one holds ``text``: True, or False at EOF or
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while line := readline_by(proc, deadline):
        if seen is not None:
            seen.append(line)
        if text in line:
            return True
    return False


@pytest.fixture
def port() -> int:
    return free_port()


class Procs:
    """Start Python subprocesses in the repo; all are killed at the end of the test."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(
        self, *args: str, wait_for: str | None = None, timeout_s: float = 20.0
    ) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
        proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(proc)
        if wait_for is not None:
            seen: list[str] = []
            if read_until(proc, wait_for, timeout_s, seen):
                return proc
            raise AssertionError(f"{args} never printed {wait_for!r}: {''.join(seen)[-2000:]}")
        return proc

    def store(self, root: object, endpoint: str) -> subprocess.Popen:
        """``autoil store --root ROOT --listen ENDPOINT``, returned once it serves."""
        args = ("-m", "autoil.cli", "store", "--root", str(root), "--listen", endpoint)
        return self.start(*args, wait_for="serving")

    def learner(
        self, config: object, work_dir: object, endpoint: str, timeout_s: float = 20.0
    ) -> subprocess.Popen:
        """``autoil learner --config CONFIG --work-dir DIR --connect ENDPOINT``, once it serves."""
        args = ("-m", "autoil.cli", "learner", "--config", str(config), "--work-dir", str(work_dir))
        return self.start(*args, "--connect", endpoint, wait_for="serving", timeout_s=timeout_s)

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


# --- nothing outlives its test -------------------------------------------------------------------

LEFTOVER_GRACE_S = 10.0
"""How long a test's children and threads may take to finish after its teardown (a process that
got SIGTERM a moment ago is still shutting down) before they count as left behind."""
PR_SET_CHILD_SUBREAPER = 36
PERSISTENT_THREADS = ("TMonitor",)  # tqdm's monitor: one per process, by design


def _children() -> dict[int, str]:
    """Live (non-zombie) children of this process: pid -> command line."""
    me, out = os.getpid(), {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[1]) != me or fields[0] == "Z":
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                out[int(d)] = f.read().replace(b"\0", b" ").decode(errors="replace")[:200]
        except (OSError, ValueError):
            continue
    return out


@pytest.fixture(scope="session", autouse=True)
def _own_state_dirs(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Default spools (``$XDG_STATE_HOME/autoil/spool/<cell>``) of this session's processes live in
    its temp dir: not in the user's home, and not shared by parallel workers or runs."""
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    os.environ.pop("AUTOIL_SPOOL_DIR", None)


@pytest.fixture(scope="session", autouse=True)
def _track_sessions() -> Iterator[list]:
    """Every Zenoh session opened in this process (in tests or the code they call), recorded so a
    test that leaves one open fails; also: orphaned grandchildren are re-parented to pytest
    (Linux child subreaper), so a service whose parent was killed is seen and stopped too."""
    opened: list = []
    real_open = zenoh.open

    def recording_open(*args: object, **kwargs: object) -> object:
        session = real_open(*args, **kwargs)
        opened.append(session)
        return session

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    zenoh.open = recording_open
    try:
        yield opened
    finally:
        zenoh.open = real_open


@pytest.fixture(autouse=True)
def _nothing_left_behind(request: pytest.FixtureRequest, _track_sessions: list) -> Iterator[None]:
    """Fails the test that leaves a child process, a thread or an open Zenoh session behind (after
    ``LEFTOVER_GRACE_S``), and cleans up after it so the next test starts on a quiet machine."""
    before_children = set(_children())
    before_threads = set(threading.enumerate())
    _track_sessions.clear()
    yield
    problems = []
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    while time.monotonic() < deadline:
        left = {p: c for p, c in _children().items() if p not in before_children}
        threads = [
            t
            for t in threading.enumerate()
            if t not in before_threads
            and t.is_alive()
            and not t.name.startswith(PERSISTENT_THREADS)
        ]
        if not left and not threads:
            break
        time.sleep(0.1)
    for pid, cmd in left.items():
        problems.append(f"process {pid} still running: {cmd}")
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    problems += [f"thread {t.name!r} still running" for t in threads]
    for session in _track_sessions:
        if not session.is_closed():
            problems.append("a Zenoh session was left open")
            session.close()
    _track_sessions.clear()
    if problems:
        pytest.fail(f"{request.node.nodeid} left behind: " + "; ".join(problems), pytrace=False)


# --- where the suite's CPU goes (``AUTOIL_TEST_CPU_LOG=FILE``) -----------------------------------


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: object) -> Iterator[None]:
    """With ``AUTOIL_TEST_CPU_LOG`` set, append one line per test: its CPU seconds (this process
    plus the children it reaped: the services and cells it started) and wall seconds."""
    log = os.environ.get("AUTOIL_TEST_CPU_LOG")
    t0, w0 = os.times(), time.monotonic()
    yield
    if log:
        t1 = os.times()
        cpu = sum(t1[:4]) - sum(t0[:4])
        with open(log, "a") as f:
            f.write(f"{cpu:8.1f} {time.monotonic() - w0:8.1f} {item.nodeid}\n")


# --- parallel runs (pytest-xdist, ``make test``) ------------------------------------------------

SHARED_SCOPES = {"tests/success/": "lift-episodes"}
"""Modules whose tests share an expensive session fixture (``lift_files``): one xdist scope, so
the fixture is built once per run, not once per worker."""
SLOW_FIRST = (
    "tests/recipe/test_run.py",
    "tests/success/",
    "tests/learner/test_closed_loop.py",
    "tests/faults/test_fleet_kills.py",
    "tests/learner/test_service.py",
    "tests/telemetry/test_viewer_fleet.py",
    "tests/multihost/",
    "tests/actors/test_actor_store.py",
    "tests/telemetry/test_figures_and_view.py",
    "tests/actors/test_demo_cli.py",
    "tests/actors/test_robosuite_cell.py",
    "tests/reset_service/test_primitives.py",
    "tests/autoil/test_robomimic.py",
)
"""Modules that take longest (``--durations``), scheduled first so no worker starts one last."""


def _rank(nodeid: str) -> int:
    path = nodeid.split("::")[0]
    return next((i for i, p in enumerate(SLOW_FIRST) if path.startswith(p)), len(SLOW_FIRST))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Slow modules first (stable: file order within a module is kept)."""
    items.sort(key=lambda item: _rank(item.nodeid))


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object:
    """A module's tests on one worker (its module fixtures built once), the modules of
    ``SHARED_SCOPES`` together. (xdist's own ``loadgroup`` marks do not reach its scheduler with
    pytest 9.2, which no longer takes a node id from ``item._nodeid``.)"""
    from xdist.scheduler import LoadScopeScheduling

    class ByModule(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return next((g for p, g in SHARED_SCOPES.items() if path.startswith(p)), path)

    return ByModule(config, log)
