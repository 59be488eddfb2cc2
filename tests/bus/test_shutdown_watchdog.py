"""``stop_on_signals(shutdown_grace_s=...)``: a service whose shutdown is stuck is ended after the
grace period with its threads' stacks on stderr (exit 1), instead of living on as an orphan —
also when the shutdown is stuck in a native call that holds the GIL."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO, readline_by

STUCK = """
import threading, time
from bus.flags import stop_on_signals
stop = stop_on_signals(shutdown_grace_s=GRACE)
print("ready", flush=True)
stop.wait()
print("stopping", flush=True)
STUCK_CALL  # a shutdown that never finishes
"""


GIL_FREE = "threading.Event().wait()"
GIL_HELD = "import ctypes; ctypes.PyDLL(None).sleep(3600)"
"""``PyDLL`` keeps the GIL during the call: no Python thread can run until it returns."""


def _run(grace: str, stuck: str) -> tuple[int, str, float]:
    code = STUCK.replace("GRACE", grace).replace("STUCK_CALL", stuck)
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert readline_by(proc, time.monotonic() + 60).strip() == "ready"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        return proc.returncode, out + err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("stuck", [GIL_FREE, GIL_HELD], ids=["waiting", "native-call-with-gil"])
def test_stuck_shutdown_is_ended_with_its_stacks(stuck: str) -> None:
    rc, text, took_s = _run("1.0", stuck)
    assert rc == 1, text
    assert "stopping (ended in 1 s" in text and "Timeout (0:00:01)!" in text, text
    assert "Thread" in text and "<string>" in text  # faulthandler's dump: where it was stuck
    assert 0.9 <= took_s < 20


def test_without_a_grace_a_signal_only_sets_the_event() -> None:
    code = STUCK.replace("GRACE", "None").replace("STUCK_CALL", GIL_FREE)
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert readline_by(proc, time.monotonic() + 60).strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert readline_by(proc, time.monotonic() + 10).strip() == "stopping"
        try:
            proc.wait(timeout=2.0)
            raise AssertionError("ended without a watchdog")
        except subprocess.TimeoutExpired:
            pass
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()
