"""Telemetry of the store, success, reset and learner services (streams: see :mod:`telemetry`).

Each class wraps one :class:`telemetry.publisher.TelemetryPublisher`; the services call these
small methods from their loops and handlers. Every call only updates counters or queues a
sample: nothing here blocks. Costly reads (the store's size on disk) run on the publisher's
background thread.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from telemetry.publisher import TelemetryPublisher


def _scan_episodes(episodes_dir: Path) -> tuple[int, int]:
    """(files, bytes) of ``episodes_dir/*/*.mcap``."""
    n = size = 0
    if not episodes_dir.is_dir():
        return 0, 0
    for task in os.scandir(episodes_dir):
        if task.is_dir():
            for f in os.scandir(task.path):
                if f.name.endswith(".mcap"):
                    n, size = n + 1, size + f.stat().st_size
    return n, size


class StoreTelemetry:
    """``store`` stream, 1 Hz: episodes, size, ingest rates, pending ingests, tags."""

    def __init__(self, pub: TelemetryPublisher, root: Path, every_s: float = 1.0):
        self.pub, self.root = pub, Path(root)
        self._base: tuple[int, int] | None = None
        self._committed = self._committed_bytes = 0
        self._stats: Mapping[str, int] = {}
        self._tags = 0
        self._last = (time.monotonic(), 0, 0)
        pub.every(every_s, "store", self._scalars)

    def committed(self, size_bytes: int) -> None:
        """The store announced one committed episode of ``size_bytes``."""
        self._committed += 1
        self._committed_bytes += int(size_bytes)

    def tick(self, ingest_stats: Mapping[str, int], tags: int) -> None:
        self._stats, self._tags = ingest_stats, tags

    def _scalars(self) -> dict[str, float]:
        if self._base is None:  # once, on the publisher's thread: the files present at start
            self._base = _scan_episodes(self.root / "episodes")
            self._base = (self._base[0] - self._committed, self._base[1] - self._committed_bytes)
        now, c, b = time.monotonic(), self._committed, self._committed_bytes
        t0, c0, b0 = self._last
        self._last = (now, c, b)
        dt = max(now - t0, 1e-6)
        return {
            "episodes": float(self._base[0] + c),
            "size_bytes": float(self._base[1] + b),
            "ingest_episodes_per_s": (c - c0) / dt,
            "ingest_bytes_per_s": (b - b0) / dt,
            "pending": float(self._stats.get("pending", 0)),
            "pending_bytes": float(self._stats.get("pending_bytes", 0)),
            "tags": float(self._tags),
        }

    def close(self) -> None:
        self.pub.close()


class SuccessTelemetry:
    """``tags`` (one sample per tag) and ``alarms`` (one per alarm change)."""

    def __init__(self, pub: TelemetryPublisher):
        self.pub = pub

    def tag(self, tag: Any) -> None:
        """``tag``: a ``bus.messages.Tag`` just published."""
        success = {"success": 1.0, "failure": 0.0}.get(tag.label, -1.0)
        self.pub.emit(
            "tags",
            scalars={"success": success, "score": tag.score, "latency_s": tag.latency_s},
            text=f"{tag.episode_id} {tag.cell} {tag.label}",
        )

    def alarm(self, alarm: Any) -> None:
        """``alarm``: a ``bus.messages.StationarityAlarm`` raised or cleared."""
        self.pub.emit(
            "alarms",
            scalars={"z": alarm.z, "active": float(alarm.state == "raised")},
            text=f"{alarm.state} {alarm.scope}:{alarm.scope_id} policy "
            f"{alarm.policy_version}: {alarm.baseline_successes}/"
            f"{alarm.baseline_n} -> {alarm.recent_successes}/{alarm.recent_n}",
        )

    def close(self) -> None:
        self.pub.close()


class ResetTelemetry:
    """``reset`` per cell (plans sent, results seen) and ``operator`` (open requests)."""

    def __init__(self, pub: TelemetryPublisher):
        self.pub = pub

    def plan(self, plan: Any) -> None:
        """``plan``: a ``bus.messages.ResetPlan`` just sent."""
        self.pub.emit(
            "reset",
            scope=plan.cell,
            scalars={"attempt": float(plan.attempt)},
            text=f"plan {plan.plan_id}: {plan.primitive} -> {plan.target_id} "
            f"(attempt {plan.attempt})",
        )

    def result(self, result: Any) -> None:
        """``result``: a ``bus.messages.ResetResult`` received from a cell."""
        self.pub.emit(
            "reset",
            scope=result.cell,
            scalars={
                "ok": float(result.ok),
                "verified": float(result.verified),
                "duration_s": float(result.duration_s),
            },
            text=f"result {result.plan_id}: ok={result.ok} verified={result.verified} "
            f"{result.reason}".rstrip(),
        )

    def operator(self, open_requests: int, newest: Any | None = None) -> None:
        """The operator queue changed; ``newest``: the request just opened, if any."""
        text = f"{newest.cell}: {newest.kind}: {newest.reason}" if newest is not None else ""
        self.pub.emit("operator", scalars={"open_requests": float(open_requests)}, text=text)

    def close(self) -> None:
        self.pub.close()


class LearnerTelemetry:
    """``train`` (every logged step) and ``learner`` (state changes, announcements)."""

    KEYS = ("losses/train", "charts/lr", "charts/step", "timing/samples_per_s")

    def __init__(self, pub: TelemetryPublisher):
        self.pub = pub

    def progress(self, metrics: Mapping[str, float]) -> None:
        """One logged training step (the train loop's metrics dict)."""
        self.pub.emit("train", scalars={k: float(metrics[k]) for k in self.KEYS if k in metrics})

    def state(self, text: str, **scalars: float) -> None:
        self.pub.emit("learner", text=text, scalars=scalars)

    def close(self) -> None:
        self.pub.close()
