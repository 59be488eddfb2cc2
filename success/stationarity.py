"""Stationarity monitor: rolling success rates per cell and per policy version, and a drop alarm.

Streams: every non-error tag is one outcome (success = 1) of two streams: ``("cell", cell,
policy_version)`` and ``("policy", "all", policy_version)``. A new policy version starts new
streams (its own baseline).

Rule (documented contract):

- *baseline* = the first ``window`` outcomes of the stream (frozen once full);
- *recent* = the last ``window`` outcomes after the baseline (a rolling window);
- with ``recent_n >= min_count``, the one-sided two-proportion z statistic with pooled variance
  ``z = (p_base - p_recent) / sqrt(p (1 - p) (1/n_base + 1/n_recent))`` is computed;
- **raise** when ``z >= z_alarm`` (default 2.33, p < 0.01 one-sided) and ``p_base - p_recent >=
  min_drop`` (default 0.10); **clear** a raised alarm when ``z < z_clear`` (default 1.0).

Only changes of state are returned by :meth:`StationarityMonitor.observe` (raised once, cleared
once). The rolling rate of a stream is its last ``window`` outcomes (baseline included).
Thread-safe (one lock): the worker observes, the main loop and the status queryable read.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from bus.messages import StationarityAlarm, SuccessRate, Tag
from success.config import StationarityConfig

StreamKey = tuple[str, str, str]
"""(scope, scope_id, policy_version)."""


def z_drop(s_base: int, n_base: int, s_recent: int, n_recent: int) -> float:
    """One-sided pooled two-proportion z: positive when the recent rate is lower; 0 when the
    pooled variance is 0 (both windows all successes or all failures) or a window is empty."""
    if n_base == 0 or n_recent == 0:
        return 0.0
    p = (s_base + s_recent) / (n_base + n_recent)
    se = math.sqrt(p * (1.0 - p) * (1.0 / n_base + 1.0 / n_recent))
    return 0.0 if se == 0.0 else (s_base / n_base - s_recent / n_recent) / se


@dataclass
class _Stream:
    window: int
    baseline: list[bool] = field(default_factory=list)
    recent: deque = field(default_factory=deque)
    last: deque = field(default_factory=deque)
    total: int = 0
    alarm: StationarityAlarm | None = None

    def add(self, ok: bool) -> None:
        self.total += 1
        self.last.append(ok)
        if len(self.last) > self.window:
            self.last.popleft()
        if len(self.baseline) < self.window:
            self.baseline.append(ok)
            return
        self.recent.append(ok)
        if len(self.recent) > self.window:
            self.recent.popleft()


class StationarityMonitor:
    """Feed it tags with :meth:`observe`; read :meth:`rates` and :meth:`active_alarms`."""

    def __init__(self, cfg: StationarityConfig, detector_of: str = "any"):
        self.cfg = cfg
        self._streams: dict[StreamKey, _Stream] = {}
        self._lock = threading.Lock()
        self.rule = (
            f"z>={cfg.z_alarm} drop>={cfg.min_drop} recent_n>={cfg.min_count} "
            f"window={cfg.window} clear z<{cfg.z_clear}"
        )

    def observe(self, tag: Tag) -> list[StationarityAlarm]:
        """Count one tag (``error`` tags are ignored); the alarms whose state it changed."""
        if tag.label == "error":
            return []
        keys = (("cell", tag.cell, tag.policy_version), ("policy", "all", tag.policy_version))
        changes = []
        with self._lock:
            for key in keys:
                stream = self._streams.setdefault(key, _Stream(self.cfg.window))
                stream.add(tag.label == "success")
                change = self._evaluate(key, stream, tag)
                if change is not None:
                    changes.append(change)
        return changes

    def _evaluate(self, key: StreamKey, s: _Stream, tag: Tag) -> StationarityAlarm | None:
        n_b, s_b = len(s.baseline), sum(s.baseline)
        n_r, s_r = len(s.recent), sum(s.recent)
        if len(s.baseline) < self.cfg.window or n_r < self.cfg.min_count:
            return None
        z = z_drop(s_b, n_b, s_r, n_r)
        drop = s_b / n_b - s_r / n_r
        raised = s.alarm is not None
        if not raised and z >= self.cfg.z_alarm and drop >= self.cfg.min_drop:
            state = "raised"
        elif raised and z < self.cfg.z_clear:
            state = "cleared"
        else:
            return None
        alarm = StationarityAlarm(
            scope=key[0],
            scope_id=key[1],
            policy_version=key[2],
            detector=tag.detector,
            state=state,
            baseline_successes=s_b,
            baseline_n=n_b,
            recent_successes=s_r,
            recent_n=n_r,
            z=round(z, 4),
            rule=self.rule,
            episode_id=tag.episode_id,
            t_unix_ns=time.time_ns(),
        )
        s.alarm = alarm if state == "raised" else None
        return alarm

    def rates(self) -> list[SuccessRate]:
        """The rolling rate of every stream (its last ``window`` outcomes), sorted by key."""
        with self._lock:
            return [
                SuccessRate(
                    scope=k[0],
                    scope_id=k[1],
                    policy_version=k[2],
                    successes=sum(s.last),
                    n=len(s.last),
                    total=s.total,
                )
                for k, s in sorted(self._streams.items())
            ]

    def active_alarms(self) -> list[StationarityAlarm]:
        with self._lock:
            return [s.alarm for _, s in sorted(self._streams.items()) if s.alarm is not None]
