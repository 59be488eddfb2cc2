"""The one runner of every long-running command (store, success, learner, reset, router, actor,
demo, viewer): logging, SIGINT/SIGTERM, the shutdown deadline, the heartbeat and main loop, and
the one-line error exit.

A service's ``main`` parses its flags, then hands the runner a body that builds its parts::

    def main(argv=None) -> int:
        args = build_parser().parse_args(argv)
        return run_command("store", args.verbose, lambda stop: serve_store(args, stop),
                           shutdown_grace_s=SHUTDOWN_GRACE_S)

and the body's main loop is :func:`serve`: it ticks the heartbeat after every step and stops
when ``stop`` is set (a signal). A body may return an exit code (None: 0); an exception of one
of ``exits`` ends the command with that exit's code and one line on stderr, ``autoil PROG:
MESSAGE`` — never a traceback for a usage, config or bus error.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from bus.errors import BusError, ConfigError
from bus.flags import setup_logging, stop_on_signals
from bus.liveness import Heartbeat
from bus.session import Bus


@dataclass(frozen=True)
class Exit:
    """How a command ends on an exception of ``kind``: exit ``code`` with the line ``say(exc)``."""

    kind: type[BaseException] | tuple[type[BaseException], ...]
    code: int = 2
    say: Callable[[BaseException], str] = str


DEFAULT_EXITS = (Exit((BusError, ConfigError)),)
"""A bus or config error: exit 2 with its message."""


def run_command(
    prog: str,
    verbose: int,
    body: Callable[[threading.Event], int | None],
    *,
    exits: Sequence[Exit] = DEFAULT_EXITS,
    shutdown_grace_s: float | None = None,
) -> int:
    """Set up logging (``verbose``: -v count) and the stop event (``bus.flags.stop_on_signals``:
    with ``shutdown_grace_s``, a shutdown stuck past it is ended with every thread's stack in
    the log), run ``body(stop)`` and return its exit code; the first of ``exits`` whose kind
    matches a raised exception gives the code and the line on stderr."""
    setup_logging(verbose)
    stop = stop_on_signals(shutdown_grace_s)
    try:
        code = body(stop)
    except Exception as exc:
        for ex in exits:
            if isinstance(exc, ex.kind):
                print(f"autoil {prog}: {ex.say(exc)}", file=sys.stderr, flush=True)
                return ex.code
        raise
    return 0 if code is None else int(code)


Step = Callable[[], Mapping[str, str] | None]
"""One turn of a main loop; returns the heartbeat's new fields (``state`` among them, or not)."""


def serve(
    bus: Bus,
    stop: threading.Event,
    step: Step,
    *,
    wait_s: float = 0.0,
    state: str = "ok",
    stall_after_s: float | None = None,
    heartbeat: Heartbeat | None = None,
    on_stop: Sequence[Callable[[], None]] = (),
) -> None:
    """Run ``step`` until ``stop`` is set, ticking the heartbeat with what it returns (a step
    that blocks does so itself, e.g. on a queue with a timeout; ``wait_s``: a pause between
    steps that a stop cuts short). Then, always: stop the heartbeat and call ``on_stop`` in
    order. ``heartbeat``: the service's own (made earlier); else one is made here with
    ``state`` and ``stall_after_s``."""
    hb = heartbeat or Heartbeat(bus, state=state, stall_after_s=stall_after_s)
    try:
        while not stop.is_set():
            fields = dict(step() or {})
            hb.tick(fields.pop("state", None), **fields)
            if wait_s and stop.wait(wait_s):
                break
    finally:
        hb.stop()
        for close in on_stop:
            close()
