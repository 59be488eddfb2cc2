"""One episode -> one ``Tag``: fetch over the bus, run the task's detector.

:class:`Tagger` is the worker-side half of the success service. A fetch that fails transiently
(no reply in time, the store answered ``io`` or ``busy``, a transport error or an OSError)
is tried ``fetch_attempts`` times with a doubling backoff, each failure logged; when every try
failed, :meth:`Tagger.tag` raises :class:`TagDeferred` and the episode gets no tag (the service
tries it again later: a read that failed says nothing about the episode). Every other failure
(no detector for the task, bytes that do not verify, a file that does not parse, a detector that
cannot judge it or crashes, a store that answers it has no such episode) becomes an ``error``
tag whose ``reason`` says what happened.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bus.blobs import fetch_blob
from bus.errors import BusError, MessageError
from bus.messages import EpisodeCommitted, EpisodeRow, Tag
from bus.queries import RemoteError
from bus.session import Bus
from episodes.format import episode_from_bytes
from success.config import SuccessConfig
from success.detectors.env import EnvDetector

log = logging.getLogger("autoil.success")

TRANSIENT_CODES = ("io", "busy")
"""The store's refusals that say "try again later" (replay_store.errors); its other answers
(``not_found``, ``bad_request``...) are final for that episode."""


def transient(exc: BaseException) -> bool:
    """Does this fetch failure say nothing about the episode (a read to try again)?"""
    if isinstance(exc, RemoteError):
        return exc.code in TRANSIENT_CODES
    return isinstance(exc, (BusError, OSError)) and not isinstance(exc, MessageError)


@dataclass(frozen=True)
class Job:
    """A committed episode waiting for its tag."""

    episode_id: str
    task: str
    cell: str
    policy_version: str
    committed_unix_ns: int

    @staticmethod
    def of_commit(msg: EpisodeCommitted) -> Job:
        m = msg.meta
        return Job(m.episode_id, m.task, m.cell, m.policy_version, msg.committed_unix_ns)

    @staticmethod
    def of_row(row: EpisodeRow) -> Job:
        return Job(row.episode_id, row.task, row.cell, row.policy_version, row.committed_unix_ns)


class TagDeferred(Exception):
    """The episode could not be read (every try failed transiently): no tag; try it later."""


class Tagger:
    """Turns jobs into tags with the detectors of ``detectors`` (task -> detector).

    ``stop``, when set, cuts a fetch's backoff short (the episode is deferred)."""

    def __init__(
        self,
        cfg: SuccessConfig,
        bus: Bus,
        detectors: Mapping[str, Any],
        stop: threading.Event | None = None,
    ):
        self.cfg, self.bus, self.detectors = cfg, bus, detectors
        self.default = EnvDetector() if cfg.default_detector == "env" else None
        self._stop = stop or threading.Event()
        self.fetch_failures = 0
        """Transient fetch failures seen (every try counted)."""

    def wants(self, job: Job) -> bool:
        """False for tasks whose labels come from people (``human``): they stay untagged."""
        return self.cfg.detector_for(job.task) != "human"

    def tag(self, job: Job) -> Tag:
        """The tag of ``job`` (``error`` with a reason when the episode cannot be judged);
        blocks on the fetch and its retries. TagDeferred when the episode could not be read."""
        name = self.cfg.detector_for(job.task) or "none"
        detector = self.detectors.get(job.task) if job.task in self.cfg.detectors else self.default
        version = getattr(detector, "version", "0")
        try:
            if detector is None:
                raise _Failed(f"no detector configured for task {job.task!r}")
            label, score = self._detect(job, detector)
            verdict, reason = ("success" if label else "failure"), ""
        except _Failed as exc:
            verdict, score, reason = "error", 0.0, str(exc)[:500]
            log.warning("error tag for %s: %s", job.episode_id, reason)
        latency_s = max(0.0, (time.time_ns() - job.committed_unix_ns) / 1e9)
        return Tag(
            episode_id=job.episode_id,
            label=verdict,
            score=float(score),
            detector=name,
            detector_version=version,
            latency_s=latency_s,
            reason=reason,
            t_unix_ns=time.time_ns(),
            cell=job.cell,
            policy_version=job.policy_version,
        )

    def fetch(self, episode_id: str) -> bytes:
        """The episode's file, sha256-verified; transient failures tried again (bounded).

        TagDeferred after ``fetch_attempts`` transient failures (or on stop); _Failed for a
        failure that is not (:func:`transient`: bytes that do not verify, ``not_found``)."""
        key, wait_s = self.bus.keys.store_episodes("read"), self.cfg.fetch_backoff_s
        for attempt in range(1, self.cfg.fetch_attempts + 1):
            try:
                return fetch_blob(self.bus, key, episode_id, timeout_s=self.cfg.fetch_timeout_s)
            except (BusError, OSError) as exc:
                what = f"{type(exc).__name__}: {exc}"
                if not transient(exc):  # bytes that do not verify, the store's final answer
                    raise _Failed(f"cannot fetch the episode: {what}") from exc
                self.fetch_failures += 1
                if attempt == self.cfg.fetch_attempts or self._stop.is_set():
                    log.warning(
                        "%s: fetch failed %d time(s), last: %s; no tag, deferred",
                        episode_id,
                        attempt,
                        what,
                    )
                    raise TagDeferred(f"cannot read {episode_id}: {what}") from exc
                log.info(
                    "%s: fetch try %d/%d failed (%s); again in %.2f s",
                    episode_id,
                    attempt,
                    self.cfg.fetch_attempts,
                    what,
                    wait_s,
                )
                if self._stop.wait(wait_s):
                    raise TagDeferred(f"stopped while retrying {episode_id}: {what}") from exc
                wait_s = min(self.cfg.retry_max_backoff_s, 2 * wait_s)
        raise AssertionError("unreachable: the last try returns or raises")

    def _detect(self, job: Job, detector: Any) -> tuple[bool, float]:
        data = self.fetch(job.episode_id)
        try:
            episode = episode_from_bytes(data, job.episode_id)
        except MessageError as exc:
            raise _Failed(f"unreadable episode: {exc}") from exc
        if episode.meta.episode_id != job.episode_id:
            raise _Failed(f"the file holds episode {episode.meta.episode_id!r}")
        try:
            label, score = detector.detect(episode)
        except MessageError as exc:  # DetectorError and validation problems
            raise _Failed(f"{detector.name}: {exc}") from exc
        except Exception as exc:  # a detector bug must not kill the worker
            log.exception("detector %s failed on %s", detector.name, job.episode_id)
            raise _Failed(f"{detector.name} crashed: {type(exc).__name__}: {exc}") from exc
        return bool(label), min(1.0, max(0.0, float(score)))


class _Failed(Exception):
    """Internal: the reason of an ``error`` tag."""
