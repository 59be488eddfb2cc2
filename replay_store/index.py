"""The store's index: one SQLite file (WAL mode) of episodes, tags and checkpoints.

Everything in it is derived: episodes and checkpoints from their files, tags from the append-only
``tags.jsonl`` log (see :mod:`replay_store.rebuild`). Thread-safe: one connection behind a lock
(Zenoh handlers call in from several threads). Every write is one committed transaction.

Tags: ``tags`` is append-only history. The *newest* tag is the one received last (highest
``id``; replaying ``tags.jsonl`` keeps that order). The newest tag per detector wins for that
detector; an episode's ``latest tag`` is its newest tag overall. Tags of episodes not (yet) in the
index are kept: the commit event and the tag can race, and a tag never reaches an unknown episode
list row until the episode is committed.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bus.messages import EpisodeMeta, EpisodeQuery, EpisodeRow, Tag

_META_FIELDS = tuple(f.name for f in dataclasses.fields(EpisodeMeta))
_TAG_FIELDS = (
    "episode_id",
    "label",
    "score",
    "detector",
    "detector_version",
    "latency_s",
    "reason",
    "t_unix_ns",
    "cell",
    "policy_version",
)

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS episodes (
    episode_id TEXT PRIMARY KEY, task TEXT NOT NULL, cell TEXT NOT NULL, source TEXT NOT NULL,
    n_steps INTEGER NOT NULL, policy_version TEXT NOT NULL, env_success INTEGER, seed INTEGER,
    round INTEGER NOT NULL, run_id TEXT NOT NULL, config_hash TEXT NOT NULL,
    control_hz REAL NOT NULL, operator_s REAL NOT NULL, started_unix_ns INTEGER NOT NULL,
    ended_unix_ns INTEGER NOT NULL, extra TEXT NOT NULL,
    path TEXT NOT NULL, size_bytes INTEGER NOT NULL, sha256 TEXT NOT NULL,
    committed_unix_ns INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS episodes_commit ON episodes (committed_unix_ns, episode_id);
CREATE TABLE IF NOT EXISTS tags (
    id INTEGER PRIMARY KEY AUTOINCREMENT, episode_id TEXT NOT NULL, label TEXT NOT NULL,
    score REAL NOT NULL, detector TEXT NOT NULL, detector_version TEXT NOT NULL,
    latency_s REAL NOT NULL, reason TEXT NOT NULL, t_unix_ns INTEGER NOT NULL,
    cell TEXT NOT NULL, policy_version TEXT NOT NULL, received_ns INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS tags_episode ON tags (episode_id, id);
CREATE TABLE IF NOT EXISTS checkpoints (
    policy TEXT NOT NULL, version TEXT NOT NULL, sha256 TEXT NOT NULL,
    size_bytes INTEGER NOT NULL, sidecar_json TEXT NOT NULL, path TEXT NOT NULL,
    created_unix_ns INTEGER NOT NULL, PRIMARY KEY (policy, version)
);
"""

_LATEST = """
SELECT t.* FROM tags t JOIN (SELECT episode_id, MAX(id) AS mid FROM tags GROUP BY episode_id) m
ON t.id = m.mid
"""


def _episode_where(q: EpisodeQuery) -> tuple[str, list[Any]]:
    clauses, args = [], []
    for name in ("task", "source", "round", "policy_version", "run_id"):
        value = getattr(q, name)
        if value is not None:
            clauses.append(f"e.{name} = ?")
            args.append(value)
    if q.since_unix_ns is not None:
        clauses.append("e.committed_unix_ns >= ?")
        args.append(q.since_unix_ns)
    if q.until_unix_ns is not None:
        clauses.append("e.committed_unix_ns < ?")
        args.append(q.until_unix_ns)
    if q.after_unix_ns is not None:  # the keyset cursor, in the listing's order
        clauses.append("(e.committed_unix_ns, e.episode_id) > (?, ?)")
        args += [q.after_unix_ns, q.after_episode_id]
    if q.label == "untagged":
        clauses.append("lt.label IS NULL")
    elif q.label is not None:
        clauses.append("lt.label = ?")
        args.append(q.label)
    return (" WHERE " + " AND ".join(clauses)) if clauses else "", args


class Index:
    """The SQLite index of one store root. Close it (or use ``with``)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA_SQL)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Index:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _rows(self, sql: str, args: list[Any] | tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(r) for r in self._db.execute(sql, args).fetchall()]

    # --- episodes ------------------------------------------------------------------------------
    def add_episode(
        self, meta: EpisodeMeta, path: str, size_bytes: int, sha256: str, committed_unix_ns: int
    ) -> None:
        """Insert (or replace, for a reindex) one committed episode."""
        values = [getattr(meta, f) for f in _META_FIELDS]
        values[_META_FIELDS.index("extra")] = json.dumps(dict(meta.extra), sort_keys=True)
        cols = _META_FIELDS + ("path", "size_bytes", "sha256", "committed_unix_ns")
        sql = (
            f"INSERT OR REPLACE INTO episodes ({', '.join(cols)}) "
            f"VALUES ({', '.join('?' * len(cols))})"
        )
        with self._tx() as db:
            db.execute(sql, values + [path, size_bytes, sha256, committed_unix_ns])

    def episode(self, episode_id: str) -> dict[str, Any] | None:
        """The index row of one episode (meta fields, path, size_bytes, sha256...), or None."""
        rows = self._rows("SELECT * FROM episodes WHERE episode_id = ?", (episode_id,))
        return _decode_row(rows[0]) if rows else None

    def episode_ids(self) -> set[str]:
        return {r["episode_id"] for r in self._rows("SELECT episode_id FROM episodes")}

    def query(self, q: EpisodeQuery) -> tuple[list[dict[str, Any]], int]:
        """(one page of rows with ``latest_tag`` {label, score, detector} or None, total),
        ordered by (commit time, episode id); ``total`` counts every row matching ``q``'s
        filters and cursor (see ``EpisodeQuery``)."""
        where, args = _episode_where(q)
        base = f"FROM episodes e LEFT JOIN ({_LATEST}) lt ON lt.episode_id = e.episode_id{where}"
        total = self._rows(f"SELECT COUNT(*) AS n {base}", args)[0]["n"]
        rows = self._rows(
            f"SELECT e.*, lt.label AS t_label, lt.score AS t_score, lt.detector AS t_detector "
            f"{base} ORDER BY e.committed_unix_ns, e.episode_id LIMIT ? OFFSET ?",
            args + [q.limit, q.offset],
        )
        return [_decode_row(r) for r in rows], int(total)

    # --- tags ----------------------------------------------------------------------------------
    def add_tag(self, tag: Tag, received_ns: int) -> None:
        values = [getattr(tag, f) for f in _TAG_FIELDS] + [received_ns]
        cols = _TAG_FIELDS + ("received_ns",)
        sql = f"INSERT INTO tags ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
        with self._tx() as db:
            db.execute(sql, values)

    def tags(self, episode_id: str) -> list[dict[str, Any]]:
        """The tag history of an episode, oldest first."""
        return self._rows("SELECT * FROM tags WHERE episode_id = ? ORDER BY id", (episode_id,))

    def commit_times(self) -> dict[str, int]:
        """episode_id -> committed_unix_ns of every indexed episode."""
        rows = self._rows("SELECT episode_id, committed_unix_ns FROM episodes")
        return {r["episode_id"]: r["committed_unix_ns"] for r in rows}

    def checkpoint_wal(self) -> None:
        """Fold the WAL into the main file (before the file is moved)."""
        with self._lock:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def tag_count(self) -> int:
        return int(self._rows("SELECT COUNT(*) AS n FROM tags")[0]["n"])

    # --- checkpoints ---------------------------------------------------------------------------
    def add_checkpoint(self, row: dict[str, Any]) -> None:
        cols = (
            "policy",
            "version",
            "sha256",
            "size_bytes",
            "sidecar_json",
            "path",
            "created_unix_ns",
        )
        sql = (
            f"INSERT OR REPLACE INTO checkpoints ({', '.join(cols)}) "
            f"VALUES ({', '.join('?' * len(cols))})"
        )
        with self._tx() as db:
            db.execute(sql, [row[c] for c in cols])

    def checkpoint(self, policy: str, version: str) -> dict[str, Any] | None:
        rows = self._rows(
            "SELECT * FROM checkpoints WHERE policy = ? AND version = ?", (policy, version)
        )
        return rows[0] if rows else None

    def checkpoints(self) -> list[dict[str, Any]]:
        return self._rows("SELECT * FROM checkpoints ORDER BY created_unix_ns, policy, version")


def _decode_row(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    out["extra"] = json.loads(out["extra"])
    if out["env_success"] is not None:
        out["env_success"] = bool(out["env_success"])
    if "t_label" in out:
        label, score, detector = out.pop("t_label"), out.pop("t_score"), out.pop("t_detector")
        out["latest_tag"] = (
            None if label is None else {"label": label, "score": score, "detector": detector}
        )
    return out


def meta_of_row(row: dict[str, Any]) -> EpisodeMeta:
    """The EpisodeMeta stored in an index row."""
    return EpisodeMeta(**{f: row[f] for f in _META_FIELDS})


def to_episode_row(row: dict[str, Any]) -> EpisodeRow:
    """The wire form of an index row (with its latest tag)."""
    tag = row.get("latest_tag") or {}
    return EpisodeRow(
        episode_id=row["episode_id"],
        task=row["task"],
        cell=row["cell"],
        source=row["source"],
        round=row["round"],
        policy_version=row["policy_version"],
        n_steps=row["n_steps"],
        env_success=row["env_success"],
        seed=row["seed"],
        committed_unix_ns=row["committed_unix_ns"],
        size_bytes=row["size_bytes"],
        sha256=row["sha256"],
        label=tag.get("label"),
        score=tag.get("score"),
        detector=tag.get("detector"),
        run_id=row["run_id"],
        operator_s=row["operator_s"],
        started_unix_ns=row["started_unix_ns"],
        ended_unix_ns=row["ended_unix_ns"],
        stages=str(row["extra"].get("stages", "")),
        collection=str(row["extra"].get("collection", "")),
        reset_target=str(row["extra"].get("reset_target", "")),
        trial=str(row["extra"].get("trial", "")),
    )
