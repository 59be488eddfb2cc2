"""``stop_on_signals(shutdown_grace_s=...)``: a service whose shutdown is stuck is ended after the
grace period with its threads' stacks on stderr (exit 70), instead of living on as an orphan."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from tests.conftest import REPO

STUCK = """
import threading, time
from bus.flags import stop_on_signals
stop = stop_on_signals(shutdown_grace_s=GRACE)
print("ready", flush=True)
stop.wait()
print("stopping", flush=True)
threading.Event().wait()  # a shutdown that never finishes
"""


def _run(grace: str) -> tuple[int, str, float]:
    proc = subprocess.Popen([sys.executable, "-c", STUCK.replace("GRACE", grace)], cwd=REPO,
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        return proc.returncode, out + err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_stuck_shutdown_is_ended_with_its_stacks() -> None:
    rc, text, took_s = _run("1.0")
    assert rc == 70, text
    assert "stopping" in text and "shutdown did not finish 1 s after the stop signal" in text
    assert "Thread" in text and "in wait" in text  # faulthandler's dump names where it was stuck
    assert 0.9 <= took_s < 20


def test_without_a_grace_a_signal_only_sets_the_event() -> None:
    proc = subprocess.Popen([sys.executable, "-c", STUCK.replace("GRACE", "None")], cwd=REPO,
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.stdout.readline().strip() == "stopping"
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
