"""Replay protection that survives restarts: the newest checkpoint announcement an actor accepted,
per policy, kept in a small file of the actor's state (spool) directory.

Every old signed announcement stays readable (the store's checkpoint listing keeps each one in
its sidecar), so a follower that remembered only in memory would accept an old one after a
restart. :class:`AnnouncementLedger` remembers the newest accepted ``(version, t_unix_ns,
sha256)`` of each policy in ``<spool>/checkpoint-announcements.json``; a restarted
:class:`actors.checkpoints.CheckpointFollower` refuses announcements older than it. Each update
is written atomically (a temporary file, fsynced, renamed over the old one, the directory
fsynced), so a crash leaves the old file or the new one, never half of either. One actor owns a
spool (its lock), so one process writes the file.

A file that cannot be read or holds something else is a :class:`bus.errors.ConfigError` naming
it: never silently an empty ledger, which would reopen the replay.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from bus.errors import ConfigError
from bus.messages import CheckpointAnnouncement

LEDGER_NAME = "checkpoint-announcements.json"
SCHEMA = 1


@dataclass(frozen=True)
class Accepted:
    """The newest announcement of one policy an actor accepted."""

    version: str
    t_unix_ns: int
    """The learner's signed announcement time, ns since the epoch."""
    sha256: str


class AnnouncementLedger:
    """``policy -> Accepted``, persisted in ``path`` (see module docstring). Thread-safe."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._newest = self._read()

    def newest(self, policy: str) -> Accepted | None:
        """The newest accepted announcement of ``policy`` (None: none yet)."""
        with self._lock:
            return self._newest.get(policy)

    def record(self, ann: CheckpointAnnouncement) -> bool:
        """Remember ``ann`` when it is newer than the policy's newest; True when written.
        Blocks for one small fsynced write (ms); OSError when the disk refuses it."""
        with self._lock:
            old = self._newest.get(ann.policy)
            if old is not None and ann.t_unix_ns <= old.t_unix_ns:
                return False
            new = {**self._newest, ann.policy: Accepted(ann.version, ann.t_unix_ns, ann.sha256)}
            self._write(new)
            self._newest = new
            return True

    def _read(self) -> dict[str, Accepted]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise self._bad(f"cannot read it: {exc}") from exc
        try:
            data = json.loads(text)
            if not isinstance(data, dict) or data.get("schema") != SCHEMA:
                raise ValueError(f"schema {data.get('schema')!r}, expected {SCHEMA}")
            out = {}
            for policy, row in dict(data["policies"]).items():
                t = row["t_unix_ns"]
                if not isinstance(t, int) or isinstance(t, bool) or t < 0:
                    raise ValueError(f"{policy}: t_unix_ns {t!r} is not a non-negative integer")
                out[str(policy)] = Accepted(str(row["version"]), t, str(row["sha256"]))
            return out
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise self._bad(f"it is not a ledger of announcements: {exc}") from exc

    def _bad(self, why: str) -> ConfigError:
        return ConfigError(
            f"{self.path}: {why}. It holds the newest checkpoint announcement this actor "
            "accepted per policy (replay protection across restarts); restore it, or delete it "
            "to accept the next validly signed announcement of any time"
        )

    def _write(self, newest: dict[str, Accepted]) -> None:
        data = {
            "schema": SCHEMA,
            "policies": {
                p: {"version": a.version, "t_unix_ns": a.t_unix_ns, "sha256": a.sha256}
                for p, a in sorted(newest.items())
            },
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps(data, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
