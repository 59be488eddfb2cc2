"""The conductor's child processes (``autoil`` subcommands with a log each) and its output."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from autoil.recipe.config import RecipeError

REPO = Path(__file__).resolve().parents[2]


def _die_with_parent(sig: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets ``sig`` when the conductor dies (even by kill -9), so no
    orphan keeps the run's store or spools locked."""

    def set_signal() -> None:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)  # PR_SET_PDEATHSIG

    return set_signal


class Procs:
    """The run's child processes: ``autoil`` subcommands with logs in ``DIR/logs``."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.running: dict[str, subprocess.Popen] = {}

    def start(
        self,
        name: str,
        *args: str,
        wait_for: str | None = None,
        timeout_s: float = 120.0,
        death_signal: int = signal.SIGTERM,
    ) -> subprocess.Popen:
        """Start ``autoil ARGS``; services stop cleanly (SIGTERM) when the conductor dies, cells
        are killed (``death_signal=SIGKILL``: a graceful cell would first finish its episode;
        its spool keeps every finished episode for the next run)."""
        log_path = self.logs / f"{name}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        with log_path.open("a") as log:
            log.write(f"\n--- {time.strftime('%Y-%m-%d %H:%M:%S')} autoil {' '.join(args)}\n")
            log.flush()
            offset = log.tell()  # wait_for is looked for in this start's output only
            proc = subprocess.Popen(
                [sys.executable, "-m", "autoil.cli", *args],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=REPO,
                env=env,
                preexec_fn=_die_with_parent(death_signal),
            )
        self.running[name] = proc
        deadline = time.monotonic() + timeout_s
        while wait_for:
            with log_path.open(errors="replace") as log:
                log.seek(offset)
                if wait_for in log.read():
                    break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RecipeError(
                    f"{name} did not start (exit {proc.poll()}); its log "
                    f"{log_path}:\n{tail(log_path)}"
                )
            time.sleep(0.2)
        return proc

    def failure(self, name: str, code: int | None) -> RecipeError:
        """The error for ``name`` having exited with ``code``: its log's tail, what to do."""
        log_path = self.logs / f"{name}.log"
        return RecipeError(
            f"{name} exited with code {code}; its log {log_path} ends:\n"
            f"{tail(log_path)}\nFix the cause, then rerun with --resume: "
            "finished stages are kept."
        )

    def check(self, names: list[str]) -> None:
        """Raise RecipeError when one of ``names`` has exited."""
        for name in names:
            proc = self.running.get(name)
            if proc is not None and proc.poll() is not None:
                raise self.failure(name, proc.returncode)

    def stop(self, name: str, timeout_s: float = 30.0) -> int | None:
        proc = self.running.pop(name, None)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.terminate()
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def stop_all(self) -> None:
        for name in list(self.running)[::-1]:
            if name != "viewer":
                self.stop(name)
        self.stop("viewer")  # last: it flushes the recording


def tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def say(text: str, who: str = "autoil run") -> None:
    print(f"[{who} {time.strftime('%H:%M:%S')}] {text}", flush=True)
