"""bus.runner: the one runner of every service's main (exit codes and lines; the main loop's
heartbeat and shutdown)."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from bus.config import BusConfig
from bus.errors import BusError, ConfigError
from bus.liveness import survey
from bus.runner import Exit, run_command, serve
from bus.session import Bus
from tests.conftest import free_port


@pytest.fixture(autouse=True)
def _signal_handlers_kept() -> Iterator[None]:
    """run_command installs SIGINT/SIGTERM handlers (as a service's main should): the test
    process gets its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_run_command_exits_by_the_first_matching_exit(capsys: pytest.CaptureFixture[str]) -> None:
    def fails(exc: BaseException) -> Callable[[threading.Event], int]:
        def body(_stop: threading.Event) -> int:
            raise exc

        return body

    assert run_command("x", 0, lambda _stop: None) == 0
    assert run_command("x", 0, lambda _stop: 3) == 3
    assert run_command("x", 0, fails(ConfigError("bad key"))) == 2
    assert capsys.readouterr().err == "autoil x: bad key\n"  # one line, no traceback
    exits = (Exit(KeyError, 4, lambda e: f"full: {e}"), Exit(BusError))
    assert run_command("x", 0, fails(KeyError("k")), exits=exits) == 4
    assert capsys.readouterr().err == "autoil x: full: 'k'\n"
    with pytest.raises(RuntimeError):  # not an expected error: the traceback stays
        run_command("x", 0, fails(RuntimeError("bug")), exits=exits)


def test_serve_ticks_the_heartbeat_until_stopped_then_closes() -> None:
    """Each step's fields (its ``state`` too) reach the heartbeat others see; a stop ends the
    loop, stops the heartbeat and runs ``on_stop``."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop, closed, steps = threading.Event(), [], []
    cfg = BusConfig(listen=(ep,), heartbeat_interval_s=0.2)
    with Bus(cfg, "store", "s0") as bus, Bus(BusConfig(connect=(ep,)), "test", "t0") as obs:

        def step() -> dict[str, str]:
            steps.append(1)
            return {"state": "busy", "steps": str(len(steps))}

        kwargs = {"wait_s": 0.05, "on_stop": (lambda: closed.append(1),)}
        t = threading.Thread(target=serve, args=(bus, stop, step), kwargs=kwargs)
        t.start()
        try:
            deadline = time.monotonic() + 20
            while True:  # until the heartbeat carries the step's state and fields
                m = {x.id: x for x in survey(obs)}.get("s0")
                if m is not None and m.heartbeat == "busy" and int(m.info["steps"]) >= 1:
                    break
                assert time.monotonic() < deadline, f"the heartbeat never showed the step: {m}"
        finally:
            stop.set()
            t.join(10)
        assert not t.is_alive() and closed == [1]
        n = len(steps)
    assert len(steps) == n  # nothing ran after the stop


def test_router_help_says_where_it_listens_by_default(capsys: pytest.CaptureFixture[str]) -> None:
    """The README shows ``--listen tcp/0.0.0.0:7447``; ``router --help`` now says why: by
    default it listens on loopback only."""
    from bus.config import DEFAULT_ENDPOINT
    from bus.router import main

    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert exc.value.code == 0 and f"listens on {DEFAULT_ENDPOINT}: this machine only" in out
    assert DEFAULT_ENDPOINT.startswith("tcp/127.0.0.1:") and "--listen tcp/0.0.0.0:7447" in out
