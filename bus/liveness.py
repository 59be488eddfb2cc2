"""Application heartbeat: proof that a process's main loop still runs, not only Zenoh's threads.

A liveliness token vanishes when a process dies, but a process stuck in its own loop keeps its
token forever (Zenoh's threads keep running). So every process also has a :class:`Heartbeat`:

- the main loop calls :meth:`Heartbeat.tick` whenever it makes progress;
- a small thread publishes a ``Heartbeat`` message every ``interval_s`` with the age of the last
  tick (``state = "stalled"`` once it is older than ``stall_after_s``);
- a queryable answers the same message on demand (``autoil status`` asks it).

If the process holds the GIL forever, neither the thread nor the queryable can answer, and
observers see the silence; if it blocks without the GIL, they see ``stalled``. Either way
:func:`survey` flags it ``hung``.

A loop with a long step that cannot tick (a simulator's hard reset, writing an episode) declares it
with :meth:`Heartbeat.busy`: for that phase the process reports the phase's state and counts as
stalled only once the phase outlasts the bound it declared. A slow machine then shows a busy cell,
not a hung one, and a phase stuck for real is still reported.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from bus import codec
from bus.errors import MessageError
from bus.messages import Heartbeat as HeartbeatMsg
from bus.session import Bus


class Heartbeat:
    """Publishes this process's heartbeat; call :meth:`tick` from the main loop."""

    def __init__(self, bus: Bus, *, state: str = "ok", stall_after_s: float | None = None):
        self.bus = bus
        self.interval_s = bus.cfg.heartbeat_interval_s
        self.stall_after_s = stall_after_s if stall_after_s is not None else 3 * self.interval_s
        self.state = state
        self.info: dict[str, str] = {}
        self._last_tick = time.monotonic()
        self._busy_s: float | None = None
        self._seq = 0
        self._stop = threading.Event()
        key = bus.keys.heartbeat(bus.role, bus.node_id)
        self._send = bus.publisher(key, best_effort=True)
        bus.queryable(key, None, lambda _k, _req: self.message())
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._thread.start()

    def tick(self, state: str | None = None, **info: str) -> None:
        """The main loop made progress (optionally: a new state and info fields)."""
        self._last_tick = time.monotonic()
        if state is not None:
            self.state = state
        if info:
            self.info.update(info)

    @contextmanager
    def busy(self, state: str, max_s: float) -> Iterator[None]:
        """A phase that makes progress without ticking for up to ``max_s`` seconds: reports
        ``state`` meanwhile and ``stalled`` only past ``max_s``; ticks again when it ends."""
        previous = self.state
        self.tick(state)
        self._busy_s = max_s
        try:
            yield
        finally:
            self._busy_s = None
            self.tick(previous)

    def message(self) -> HeartbeatMsg:
        age = time.monotonic() - self._last_tick
        limit = self._busy_s if self._busy_s is not None else self.stall_after_s
        state = "stalled" if age > limit else self.state
        self._seq += 1
        info = dict(self.info, tick_age_s=f"{age:.3f}")
        return HeartbeatMsg(
            role=self.bus.role,
            node_id=self.bus.node_id,
            seq=self._seq,
            interval_s=self.interval_s,
            unix_ns=time.time_ns(),
            state=state,
            info=info,
        )

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._send(self.message())
            except Exception:  # session closing; the next tick or stop ends this
                if self._stop.is_set():
                    return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * self.interval_s)


@dataclass(frozen=True)
class Member:
    """One process seen on the bus by :func:`survey`."""

    role: str
    id: str
    alive: bool
    heartbeat: str
    """``ok`` (or the process's own state), ``stalled``, ``silent`` (no answer) or ``none``."""
    tick_age_s: float | None
    info: dict[str, str]

    @property
    def hung(self) -> bool:
        return self.alive and self.heartbeat in ("stalled", "silent")

    def to_json(self) -> dict[str, object]:
        return {
            "role": self.role,
            "id": self.id,
            "alive": self.alive,
            "heartbeat": self.heartbeat,
            "hung": self.hung,
            "tick_age_s": self.tick_age_s,
            "info": self.info,
        }


def survey(bus: Bus, timeout_s: float = 1.5) -> list[Member]:
    """Everyone holding a token in the fleet, with their heartbeat answers (one round trip)."""
    alive = set(bus.alive(timeout_s=timeout_s))
    beats: dict[tuple[str, str], HeartbeatMsg] = {}
    for key, payload in bus.query_all(bus.keys.heartbeats_all(), None, timeout_s):
        try:
            msg = codec.decode(payload, HeartbeatMsg)
            role, node = bus.keys.parse_alive(key)
        except MessageError as exc:
            bus.count_error(exc.code, key, str(exc))
            continue
        beats[(role, node)] = msg
    members = []
    for role, node in sorted(alive | set(beats)):
        hb = beats.get((role, node))
        if hb is None:
            members.append(Member(role, node, True, "silent", None, {}))
            continue
        info = dict(hb.info)
        age = float(info.pop("tick_age_s", "nan"))
        members.append(Member(role, node, (role, node) in alive, hb.state, age, info))
    return [m for m in members if not (m.role == bus.role and m.id == bus.node_id)]
