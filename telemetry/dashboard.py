"""The live terminal dashboard of ``autoil status --watch``.

:class:`FleetWatch` listens (cell status, commits, telemetry) and keeps the latest of each;
:func:`render` turns it, the heartbeat survey and the open operator requests into one screen:
cells (alive, state, policy, episodes, last outcome, steps/s), fleet episodes/s, success rates,
learner state and loss, store size and ingest, open operator requests. Handlers only update
small dicts under a lock; rendering happens on the caller's thread.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from bus.messages import CellStatus, EpisodeCommitted, Telemetry

RATE_WINDOW_S = 60.0


@dataclass
class CellView:
    state: str = "?"
    policy: str = "-"
    episodes: int = 0
    last: str = "-"
    steps_per_s: float | None = None
    backlog: float | None = None
    reset: str = ""
    seen_s: float = field(default_factory=time.monotonic)


MAX_CELLS = 1024
"""Most cells the dashboard remembers (the longest silent one is forgotten first)."""
MAX_STREAMS = 8192
"""Most telemetry streams (scope, stream) it remembers."""


class FleetWatch:
    """What ``status --watch`` has heard since it joined; ``attach(bus)`` first."""

    def __init__(self) -> None:
        self.cells: dict[str, CellView] = {}
        self.commits: collections.deque[float] = collections.deque(maxlen=10_000)
        self.scalars: dict[tuple[str, str], dict[str, float]] = {}
        self.texts: dict[tuple[str, str], str] = {}
        self._lock = threading.Lock()

    def attach(self, bus: Any) -> None:
        k = bus.keys
        bus.subscribe(  # the key's cell, never the body's (the router binds the key to the sender)
            k.cell_status_all(),
            CellStatus,
            lambda key, s: self.on_status(s) if key == k.cell_status(s.cell) else None,
        )
        bus.subscribe(k.committed_all(), EpisodeCommitted, lambda _k, c: self.on_commit(c))
        bus.subscribe(k.telemetry_all(), Telemetry, self.on_telemetry)

    def _cell(self, cell: str) -> CellView:
        view = self.cells.get(cell)
        if view is None:
            if len(self.cells) >= MAX_CELLS:  # bounded: the longest silent cell makes room
                del self.cells[min(self.cells, key=lambda c: self.cells[c].seen_s)]
            view = self.cells[cell] = CellView()
        view.seen_s = time.monotonic()
        return view

    def on_status(self, s: CellStatus) -> None:
        with self._lock:
            self._cell(s.cell).state = s.state

    def on_commit(self, c: EpisodeCommitted) -> None:
        with self._lock:
            self.commits.append(time.monotonic())
            view = self._cell(c.meta.cell)
            view.episodes += 1
            view.policy = c.meta.policy_version

    def on_telemetry(self, key: str, t: Telemetry) -> None:
        scope, stream = key.split("/")[-2:]
        with self._lock:
            for table in (self.scalars, self.texts):  # bounded: the oldest stream makes room
                if (scope, stream) not in table and len(table) >= MAX_STREAMS:
                    del table[next(iter(table))]
            self.scalars[(scope, stream)] = dict(t.scalars)
            if t.text:
                self.texts[(scope, stream)] = t.text
            if stream in ("episode", "policy", "spool", "reset"):
                view = self._cell(scope)
                if stream == "episode":
                    ok = t.scalars.get("success", -1.0)
                    view.last = {1.0: "success", 0.0: "failure"}.get(ok, "?")
                    view.steps_per_s = t.scalars.get("steps_per_s")
                elif stream == "policy":
                    view.policy = t.text
                elif stream == "spool":
                    view.backlog = t.scalars.get("backlog_episodes")
                else:
                    view.reset = t.text

    def episodes_per_s(self) -> float:
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self.commits if now - t <= RATE_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(now - recent[0], 1e-6)

    def of_stream(self, stream: str) -> dict[str, dict[str, float]]:
        with self._lock:
            return {scope: dict(v) for (scope, s), v in self.scalars.items() if s == stream}

    def text_of(self, scope: str, stream: str) -> str:
        with self._lock:
            return self.texts.get((scope, stream), "")


def _cells_block(watch: FleetWatch, members: list) -> list[str]:
    actors = {m.id: m for m in members if m.role == "actor"}
    names = sorted(set(watch.cells) | set(actors))
    lines = [
        f"{'CELL':<16} {'ALIVE':<6} {'STATE':<14} {'POLICY':<28} {'EPIS':>5} "
        f"{'LAST':<8} {'STEPS/S':>8} {'SPOOL':>6}"
    ]
    with watch._lock:
        for name in names:
            v = watch.cells.get(name, CellView())
            m = actors.get(name)
            alive = "HUNG" if m is not None and m.hung else ("yes" if m is not None else "no")
            state = v.state if v.state != "?" or m is None else m.heartbeat
            sps = f"{v.steps_per_s:.0f}" if v.steps_per_s is not None else "-"
            spool = f"{v.backlog:.0f}" if v.backlog is not None else "-"
            lines.append(
                f"{name:<16} {alive:<6} {state:<14} {v.policy[:28]:<28} {v.episodes:>5} "
                f"{v.last:<8} {sps:>8} {spool:>6}"
            )
    return lines if names else ["(no cells seen yet)"]


def _rates_block(watch: FleetWatch) -> list[str]:
    lines = []
    for source, scalars in sorted(watch.of_stream("success_rates").items()):
        for key in sorted(k for k in scalars if k.endswith("/rate")):
            n = scalars.get(key[: -len("rate")] + "n", 0.0)
            lines.append(
                f"  success {key[: -len('/rate')]}: {scalars[key]:.2f} (n={n:.0f}) [{source}]"
            )
    return lines or ["  success rates: none yet"]


def _services_block(watch: FleetWatch, members: list) -> list[str]:
    lines = []
    for m in (m for m in members if m.role == "learner"):
        train = watch.of_stream("train").get(m.id, {})
        loss = f" loss {train['losses/train']:.4f}" if "losses/train" in train else ""
        step = f" step {train['charts/step']:.0f}" if "charts/step" in train else ""
        state = watch.text_of(m.id, "learner") or m.heartbeat
        lines.append(f"  learner {m.id}: {'HUNG' if m.hung else state}{step}{loss}")
    for m in (m for m in members if m.role == "store"):
        s = watch.of_stream("store").get(m.id, {})
        size = s.get("size_bytes")
        lines.append(
            f"  store {m.id}: "
            + (
                f"{s.get('episodes', 0):.0f} episodes, {size / 2**20:.1f} MiB, ingest "
                f"{s.get('ingest_episodes_per_s', 0):.2f} episodes/s"
                if size is not None
                else m.heartbeat
            )
        )
    return lines


def render(watch: FleetWatch, members: list, operator_requests: list, fleet: str) -> str:
    """One screen of text (no terminal control codes)."""
    lines = [
        f"autoil fleet {fleet!r} at {time.strftime('%H:%M:%S')}: {len(members)} processes, "
        f"{watch.episodes_per_s():.2f} episodes/s",
        "",
    ]
    lines += _cells_block(watch, members) + [""]
    lines += _rates_block(watch) + _services_block(watch, members)
    lines.append(f"  open operator requests: {len(operator_requests)}")
    lines += [f"    {r.request_id} {r.cell} {r.kind}: {r.reason[:80]}" for r in operator_requests]
    others = sorted({m.role for m in members} - {"actor", "learner", "store"})
    for role in others:
        ids = [m.id + (" (HUNG)" if m.hung else "") for m in members if m.role == role]
        lines.append(f"  {role}: {', '.join(ids)}")
    return "\n".join(lines)
