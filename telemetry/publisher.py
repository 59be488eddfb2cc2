"""A best-effort, never-blocking telemetry publisher for one process.

``emit`` only appends to a bounded deque (drop-oldest when full, counted in ``dropped``) and sets
an event: it costs a few microseconds and never waits for the bus, the disk or another thread's
lock held for long. A background thread takes the samples, JPEG-encodes camera frames, builds
``Telemetry`` messages and puts them on ``telemetry/{scope}/{stream}`` with congestion control
DROP (Zenoh drops rather than blocks). ``due`` is a per-stream rate limiter for callers that want
to skip building a sample at all; ``every`` runs a poll function on the background thread.

The publisher's own counters go out on the ``telemetry`` stream every ``stats_every_s``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.keys import check_id
from bus.messages import Telemetry

log = logging.getLogger("autoil.telemetry")


@dataclass(frozen=True)
class PublisherConfig:
    """How one process publishes telemetry."""

    capacity: int = 256
    """Samples queued at most; the oldest is dropped (and counted) when a new one comes."""
    max_image_side: int = 128
    """Camera frames are subsampled by an integer stride until no side exceeds this (pixels)."""
    jpeg_quality: int = 85
    """JPEG quality of camera frames (encoded on the background thread); 0: send raw pixels."""
    stats_every_s: float = 5.0
    """Period of the publisher's own ``telemetry`` stream (sent, dropped, ...); 0: never."""


@dataclass
class _Sample:
    scope: str
    stream: str
    t_ns: int
    scalars: Mapping[str, float]
    arrays: Mapping[str, np.ndarray]
    text: str
    images: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass
class _Poll:
    interval_s: float
    stream: str
    fn: Callable[[], Mapping[str, float]]
    next_s: float = 0.0


def downscale(image: np.ndarray, max_side: int) -> np.ndarray:
    """(H,W,C) -> a contiguous copy subsampled by the smallest integer stride that brings both
    sides to at most ``max_side``."""
    stride = max(1, -(-max(image.shape[0], image.shape[1]) // max(1, max_side)))
    return np.ascontiguousarray(image[::stride, ::stride])


def encode_jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """(H,W,3) uint8 RGB -> JPEG bytes as a (N,) uint8 array (OpenCV; releases the GIL)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", image[..., ::-1], (cv2.IMWRITE_JPEG_QUALITY, int(quality)))
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
    return np.asarray(buf, dtype=np.uint8).reshape(-1)


class TelemetryPublisher:
    """Telemetry of one process (``source`` = its node or cell id). Close it when done.

    ``bus`` is a :class:`bus.session.Bus` (only ``publisher`` and ``keys`` are used).
    """

    def __init__(self, bus: Any, source: str, cfg: PublisherConfig | None = None):
        self.bus, self.source = bus, check_id(source, "source")
        self.cfg = cfg or PublisherConfig()
        self.sent = self.dropped = self.rate_limited = self.errors = 0
        self._q_lock = threading.Lock()
        self._q: collections.deque[_Sample] = collections.deque(maxlen=max(1, self.cfg.capacity))
        self._next: dict[str, float] = {}
        self._polls: list[_Poll] = []
        self._senders: dict[str, Callable[[Any], None]] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    # --- called from the service's loops (never blocks) ---------------------------------------
    def due(self, stream: str, interval_s: float) -> bool:
        """True at most once per ``interval_s`` per ``stream`` (monotonic clock); a False
        answer is counted in ``rate_limited``."""
        now = time.monotonic()
        if now < self._next.get(stream, 0.0):
            self.rate_limited += 1
            return False
        self._next[stream] = now + interval_s
        return True

    def emit(
        self,
        stream: str,
        *,
        scalars: Mapping[str, float] | None = None,
        arrays: Mapping[str, np.ndarray] | None = None,
        text: str = "",
        images: Mapping[str, np.ndarray] | None = None,
        scope: str | None = None,
    ) -> None:
        """Queue one sample for ``telemetry/{scope or source}/{stream}``; returns at once.

        ``arrays`` are sent as they are (the caller must not modify them afterwards);
        ``images`` (H,W,3) uint8 are downscaled here (a small copy) and JPEG-encoded later.
        """
        if self._stop.is_set():
            return
        small = {k: downscale(v, self.cfg.max_image_side) for k, v in (images or {}).items()}
        sample = _Sample(
            scope or self.source,
            stream,
            time.monotonic_ns(),
            dict(scalars or {}),
            dict(arrays or {}),
            text,
            small,
        )
        with self._q_lock:  # the check and the append as one: the drain thread pops meanwhile
            if len(self._q) == self._q.maxlen:
                self.dropped += 1  # the deque drops the oldest sample on append
            self._q.append(sample)
        self._wake.set()

    def every(self, interval_s: float, stream: str, fn: Callable[[], Mapping[str, float]]) -> None:
        """Call ``fn()`` on the background thread every ``interval_s`` and publish its scalars
        on ``stream`` (for counters that are costly to read, e.g. a spool's backlog)."""
        self._polls.append(_Poll(interval_s, stream, fn))
        self._wake.set()

    def stats(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "dropped": self.dropped,
            "rate_limited": self.rate_limited,
            "errors": self.errors,
            "queued": len(self._q),
        }

    def close(self, timeout_s: float = 1.0) -> None:
        """Send what is queued (for at most ``timeout_s``), then stop the thread; idempotent."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout_s)

    # --- background thread -----------------------------------------------------------------------
    def _run(self) -> None:
        next_stats = time.monotonic() + self.cfg.stats_every_s
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            self._drain()
            now = time.monotonic()
            for p in self._polls:
                if now >= p.next_s:
                    p.next_s = now + p.interval_s
                    self._poll(p)
            if self.cfg.stats_every_s > 0 and now >= next_stats:
                next_stats = now + self.cfg.stats_every_s
                self.emit("telemetry", scalars={k: float(v) for k, v in self.stats().items()})
            if self._stop.is_set():
                self._drain()
                return

    def _poll(self, p: _Poll) -> None:
        try:
            self.emit(p.stream, scalars=p.fn())
        except Exception as exc:  # a poll function must not kill telemetry
            self.errors += 1
            log.debug("telemetry poll %s failed: %s", p.stream, exc)

    def _drain(self) -> None:
        while True:
            try:
                with self._q_lock:
                    s = self._q.popleft()
            except IndexError:
                return
            try:
                self._send(s)
                self.sent += 1
            except Exception as exc:  # a closing session, an invalid sample: count, go on
                self.errors += 1
                log.debug("telemetry %s/%s not sent: %s", s.scope, s.stream, exc)

    def _send(self, s: _Sample) -> None:
        arrays = dict(s.arrays)
        for name, img in s.images.items():
            if self.cfg.jpeg_quality > 0:
                arrays[f"{name}.jpg"] = encode_jpeg(img, self.cfg.jpeg_quality)
            else:
                arrays[name] = img
        msg = Telemetry(
            source=self.source,
            stream=s.stream,
            t_ns=s.t_ns,
            scalars={k: float(v) for k, v in s.scalars.items()},
            arrays=arrays,
            text=s.text,
        )
        key = self.bus.keys.telemetry(s.scope, s.stream)
        send = self._senders.get(key)
        if send is None:
            send = self._senders[key] = self.bus.publisher(key, best_effort=True)
        send(msg)
