"""Recovery: quarantining ``.partial`` leftovers, the tag log, and rebuilding the index from files.

- A ``*.partial`` file under the root is what a crash mid-write leaves; it is never indexed. At
  start-up and on reindex it is moved to ``quarantine/<same relative path>`` and reported.
- A finished file is quarantined only when it fails *validation* (not an episode, or not where
  its metadata says). A file that cannot be *read* (an OSError: EIO, EMFILE, a slow mount) is
  retried with doubling backoff; if it still fails it is reported (``Report.unreadable``, logged
  as an error) and left in place, neither indexed nor quarantined: the next start tries again.
- ``tags.jsonl`` is the durable, append-only tag log (one JSON object per line: every ``Tag``
  field plus ``received_ns``; appended and fsynced before the index row). Tags cannot be rebuilt
  from episode files, so a reindex replays this log; a torn last line is skipped and reported.
- :func:`reindex` rebuilds ``index.sqlite`` from the files alone into a temporary file and
  renames it into place. It takes the root's lock (:class:`replay_store.durable.StoreLock`), so
  it refuses to run beside a store. Commit times are taken from the old index
  when it has the episode, else from the file's modification time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from bus.errors import MessageError
from bus.messages import Tag
from episodes.format import EpisodeFileError, read_meta
from replay_store.config import Layout
from replay_store.durable import DurableDirs, StoreLock, fsync_dir
from replay_store.index import Index

log = logging.getLogger("autoil.store")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(4 * 2**20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class Report:
    """What a start-up scan or a reindex did."""

    episodes: int = 0
    tags: int = 0
    checkpoints: int = 0
    quarantined: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    """Files that could not be read after the retries: left in place, not indexed."""


def quarantine(layout: Layout, path: Path, report: Report) -> None:
    """Move ``path`` to ``quarantine/<relative path>`` (never overwriting) and report it."""
    rel = layout.relative(path)
    dest = layout.quarantine_dir / rel
    if dest.exists():
        dest = dest.with_name(f"{dest.name}.{time.time_ns()}")
    DurableDirs(layout.root).ensure(dest.parent)
    os.rename(path, dest)
    fsync_dir(dest.parent)
    fsync_dir(path.parent)
    report.quarantined.append(rel)
    log.warning("quarantined %s -> %s", rel, layout.relative(dest))


def quarantine_partials(layout: Layout, report: Report) -> None:
    for top in (layout.episodes_dir, layout.checkpoints_dir):
        if top.exists():
            for path in sorted(top.rglob("*.partial")):
                quarantine(layout, path, report)


class TagLog:
    """The append-only ``tags.jsonl``; :meth:`append` is durable (fsync) when it returns."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._dir_synced = False

    def append(self, tag: Tag, received_ns: int) -> None:
        row = dataclasses.asdict(tag) | {"received_ns": received_ns}
        line = json.dumps(row, sort_keys=True, separators=(",", ":")) + "\n"
        with self._lock, open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
            if not self._dir_synced:  # the log's name itself, if this append created it
                fsync_dir(self.path.parent)
                self._dir_synced = True

    def read(self, report: Report | None = None) -> Iterator[tuple[Tag, int]]:
        """Every valid tag with its received_ns, in log order; bad lines are reported, skipped."""
        if not self.path.exists():
            return
        with open(self.path, encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, start=1):
                try:
                    row = json.loads(line)
                    received_ns = int(row.pop("received_ns"))
                    yield Tag(**row), received_ns
                except (ValueError, TypeError, KeyError, MessageError) as exc:
                    if report is not None:
                        report.problems.append(f"tags.jsonl line {lineno}: {exc}"[:300])


def index_episode_file(layout: Layout, index: Index, path: Path, committed_ns: int) -> None:
    """Index one finished episode file; EpisodeFileError when it is not a valid episode here."""
    meta = read_meta(path)
    if layout.episode(meta.task, meta.episode_id) != path:
        raise EpisodeFileError(f"{layout.relative(path)} holds {meta.task}/{meta.episode_id}")
    index.add_episode(
        meta, layout.relative(path), path.stat().st_size, sha256_file(path), committed_ns
    )


def _read_error(exc: BaseException | None) -> OSError | None:
    """The OSError behind a failed read (the readers wrap it in EpisodeFileError), or None."""
    while exc is not None:
        if isinstance(exc, OSError):
            return exc
        exc = exc.__cause__
    return None


def index_or_quarantine(
    layout: Layout,
    index: Index,
    path: Path,
    committed_ns: int,
    report: Report,
    *,
    read_attempts: int = 4,
    backoff_s: float = 0.1,
) -> bool:
    """Index one finished file; True when indexed. Quarantines it only when it is invalid; an
    OSError is retried ``read_attempts`` times (sleeping ``backoff_s``, doubling), then the file
    is reported in ``report.unreadable`` and left where it is. Blocks for the retries."""
    rel, delay_s = layout.relative(path), backoff_s
    for attempt in range(1, read_attempts + 1):
        try:
            index_episode_file(layout, index, path, committed_ns)
            return True
        except (OSError, EpisodeFileError) as exc:
            err = _read_error(exc)
            if err is None:
                report.problems.append(str(exc))
                quarantine(layout, path, report)
                return False
            if attempt == read_attempts:
                msg = (
                    f"{rel}: cannot be read after {read_attempts} attempts ({err}); left in "
                    "place, not indexed, not quarantined: fix the cause and restart the "
                    "store"
                )
                log.error("%s", msg)
                report.unreadable.append(rel)
                report.problems.append(msg)
                return False
            log.warning(
                "%s: read failed (%s); retry %d of %d in %.2f s",
                rel,
                err,
                attempt,
                read_attempts - 1,
                delay_s,
            )
            time.sleep(delay_s)
            delay_s *= 2
    return False


def episode_files(layout: Layout) -> list[Path]:
    return sorted(layout.episodes_dir.glob("*/*.mcap")) if layout.episodes_dir.exists() else []


def startup_scan(
    layout: Layout, index: Index, *, read_attempts: int = 4, backoff_s: float = 0.1
) -> Report:
    """Quarantine leftovers; index finished files the index lacks (crash after the rename).

    Invalid files are quarantined; unreadable ones retried, then reported and left in place.
    """
    report = Report()
    layout.make_dirs()
    quarantine_partials(layout, report)
    known = index.episode_ids()
    for path in episode_files(layout):
        if path.stem in known:
            continue
        if index_or_quarantine(
            layout,
            index,
            path,
            time.time_ns(),
            report,
            read_attempts=read_attempts,
            backoff_s=backoff_s,
        ):
            report.episodes += 1
            log.info("indexed %s found on disk", layout.relative(path))
    return report


def _old_commit_times(layout: Layout) -> dict[str, int]:
    if not layout.index_path.exists():
        return {}
    try:
        with Index(layout.index_path) as old:
            return old.commit_times()
    except Exception as exc:  # a corrupt old index is exactly why one reindexes
        log.warning("old index unreadable (%s); commit times from file mtimes", exc)
        return {}


def _checkpoints_into(layout: Layout, index: Index, report: Report) -> None:
    for path in sorted(layout.checkpoints_dir.glob("*/*.safetensors")):
        sidecar = path.with_suffix(".json")
        index.add_checkpoint(
            {
                "policy": path.parent.name,
                "version": path.stem,
                "sha256": sha256_file(path),
                "size_bytes": path.stat().st_size,
                "path": layout.relative(path),
                "sidecar_json": sidecar.read_text() if sidecar.exists() else "",
                "created_unix_ns": path.stat().st_mtime_ns,
            }
        )
        report.checkpoints += 1


def reindex(root: Path, *, read_attempts: int = 4, backoff_s: float = 0.1) -> Report:
    """Rebuild ``root/index.sqlite`` from the episode and checkpoint files and ``tags.jsonl``.

    Holds the root's lock throughout (StoreLocked while a store runs on it).
    """
    with StoreLock(Path(root)):
        return _reindex(Layout(Path(root)), read_attempts, backoff_s)


def _reindex(layout: Layout, read_attempts: int, backoff_s: float) -> Report:
    report = Report()
    layout.make_dirs()
    quarantine_partials(layout, report)
    times = _old_commit_times(layout)
    tmp = layout.root / "index.sqlite.rebuild"
    for stale in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
        stale.unlink(missing_ok=True)
    with Index(tmp) as index:
        for path in episode_files(layout):
            try:
                committed_ns = times.get(path.stem) or path.stat().st_mtime_ns
            except OSError:
                committed_ns = time.time_ns()  # index_or_quarantine retries and reports it
            if index_or_quarantine(
                layout,
                index,
                path,
                committed_ns,
                report,
                read_attempts=read_attempts,
                backoff_s=backoff_s,
            ):
                report.episodes += 1
        _checkpoints_into(layout, index, report)
        for tag, received_ns in TagLog(layout.tags_log).read(report):
            index.add_tag(tag, received_ns)
            report.tags += 1
        index.checkpoint_wal()
    for suffix in ("-wal", "-shm"):
        Path(f"{layout.index_path}{suffix}").unlink(missing_ok=True)
    os.replace(tmp, layout.index_path)
    return report
