"""One episode -> one ``Tag``: fetch over the bus, run the task's detector, never raise.

:class:`Tagger` is the worker-side half of the success service. Every failure (no detector for
the task, the store cannot serve the episode, the file does not parse, the detector cannot judge
it or crashes) becomes an ``error`` tag whose ``reason`` says what happened.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bus.blobs import fetch_blob
from bus.errors import BusError, MessageError
from bus.messages import EpisodeCommitted, EpisodeRow, Tag
from bus.session import Bus
from episodes.format import episode_from_bytes
from success.config import SuccessConfig
from success.detectors.env import EnvDetector

log = logging.getLogger("autoil.success")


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


class Tagger:
    """Turns jobs into tags with the detectors of ``detectors`` (task -> detector)."""

    def __init__(self, cfg: SuccessConfig, bus: Bus, detectors: Mapping[str, Any]):
        self.cfg, self.bus, self.detectors = cfg, bus, detectors
        self.default = EnvDetector() if cfg.default_detector == "env" else None

    def wants(self, job: Job) -> bool:
        """False for tasks whose labels come from people (``human``): they stay untagged."""
        return self.cfg.detector_for(job.task) != "human"

    def tag(self, job: Job) -> Tag:
        """The tag of ``job`` (``error`` with a reason when anything fails); blocks on the fetch."""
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

    def _detect(self, job: Job, detector: Any) -> tuple[bool, float]:
        key = self.bus.keys.store_episodes("read")
        try:
            data = fetch_blob(self.bus, key, job.episode_id, timeout_s=self.cfg.fetch_timeout_s)
        except (BusError, MessageError) as exc:
            raise _Failed(f"cannot fetch the episode: {type(exc).__name__}: {exc}") from exc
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
