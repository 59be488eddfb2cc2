"""Offline access to a store root's files, for ``audit``, ``train``, ``label`` and ``view``.

Reads ``ROOT/index.sqlite`` read-only (or, without an index, the episode files' metadata), the
append-only tag log ``ROOT/tags.jsonl`` and the episode files ``ROOT/episodes/<task>/<id>.mcap``.
``ROOT`` may also be any folder of episode files (:mod:`episodes.folders`): its episodes are the
``*.mcap`` files below it, its tags ``FOLDER/tags.jsonl``.
The tag log format is the store's (one JSON object per line: every ``Tag`` field plus
``received_ns``, sorted keys); :meth:`StoreRoot.append_tag` appends in that format and fsyncs. A
running store does not re-read the log: its index learns appended tags on ``autoil episodes
reindex`` (store stopped), so with a store running publish tags on the bus instead.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sqlite3
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from bus.errors import MessageError
from bus.messages import Tag
from episodes.folders import check_root, episode_files, is_store_root
from episodes.format import Episode, EpisodeFileError, read_episode, read_meta


@dataclass(frozen=True)
class EpisodeRef:
    """One committed episode of the root (the fields the offline tools need)."""

    episode_id: str
    task: str
    cell: str
    policy_version: str
    env_success: bool | None
    path: Path
    committed_unix_ns: int


class StoreRoot:
    """A store directory or a folder of episode files, read offline. Raises
    :class:`episodes.folders.NotEpisodesError` (a FileNotFoundError) when ``root`` is neither."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        check_root(self.root)  # NotEpisodesError unless a store root or a folder of files
        self.tags_path = self.root / "tags.jsonl"

    def episodes(self, task: str | None = None) -> list[EpisodeRef]:
        """Committed episodes in commit order (index order; file order without an index)."""
        index = self.root / "index.sqlite"
        use_index = index.exists() and is_store_root(self.root)
        refs = self._from_index(index) if use_index else self._from_files()
        return [r for r in refs if task is None or r.task == task]

    def _from_index(self, index: Path) -> list[EpisodeRef]:
        db = sqlite3.connect(f"file:{index}?mode=ro", uri=True)
        try:
            rows = db.execute(
                "SELECT episode_id, task, cell, policy_version, env_success, path, "
                "committed_unix_ns FROM episodes ORDER BY committed_unix_ns, episode_id"
            ).fetchall()
        finally:
            db.close()
        return [
            EpisodeRef(e, t, c, p, None if s is None else bool(s), self.root / path, int(n))
            for e, t, c, p, s, path, n in rows
        ]

    def _from_files(self) -> list[EpisodeRef]:
        out = []
        for path in episode_files(self.root):
            try:
                m = read_meta(path)
            except EpisodeFileError:
                continue
            out.append(
                EpisodeRef(
                    m.episode_id,
                    m.task,
                    m.cell,
                    m.policy_version,
                    m.env_success,
                    path,
                    path.stat().st_mtime_ns,
                )
            )
        return out

    def read(self, ref: EpisodeRef) -> Episode:
        """The whole episode; EpisodeFileError when its file is unreadable."""
        return read_episode(ref.path)

    def tags(self) -> Iterator[Tag]:
        """Every valid tag of the log, oldest first (bad lines are skipped)."""
        if not self.tags_path.exists():
            return
        with open(self.tags_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    row = json.loads(line)
                    row.pop("received_ns", None)
                    yield Tag(**row)
                except (ValueError, TypeError, MessageError):
                    continue

    def latest_tags(self, detector: str) -> dict[str, Tag]:
        """episode_id -> the newest tag of ``detector`` (the newest of a detector wins)."""
        out: dict[str, Tag] = {}
        for tag in self.tags():
            if tag.detector == detector:
                out[tag.episode_id] = tag
        return out

    def append_tag(self, tag: Tag) -> None:
        """Append ``tag`` to ``tags.jsonl`` in the store's format; durable when it returns."""
        row = dataclasses.asdict(tag) | {"received_ns": time.time_ns()}
        line = json.dumps(row, sort_keys=True, separators=(",", ":")) + "\n"
        with open(self.tags_path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
