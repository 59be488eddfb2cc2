"""A durable on-disk spool of episode chunks: what an actor keeps until the store commits it.

Layout under ``root`` (one process owns a spool; ``root/.lock`` is held with ``flock``)::

    episodes/<episode_id>/<seq:06d>.chunk        a non-final chunk: bytes of codec.encode(chunk)
    episodes/<episode_id>/<seq:06d>.final.chunk  the final chunk; its presence seals the episode
    rejected/<episode_id>/                       episodes the store refused, with reason.txt
    orphaned/<episode_id>/                       unsealed episodes found at start (actor crashed
                                                 mid-episode); kept for a person, never sent
    trash/                                       committed episodes being deleted

Every file is written atomically (tmp file, fsync, rename, directory fsync), so a crash leaves
either the whole chunk or nothing (plus a ``.tmp`` file, removed at the next start). An episode is
*sealed* once its final chunk is on disk; a final chunk is accepted only when every lower seq is
already spooled, so a sealed episode is complete. ``max_bytes`` bounds the bytes under
``episodes/``; ``rejected/`` and ``orphaned/`` are reported in :meth:`Spool.stats`, not limited.

Thread safety: ``append`` (the actor's thread) and the deliverer's calls may run concurrently. The
index is guarded by a lock that is never held during disk I/O of another caller's episode.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus import codec
from bus.errors import MessageError
from bus.keys import check_id
from bus.messages import EpisodeChunk
from episodes.format import fsync_dir

log = logging.getLogger("autoil.actors.spool")

_CHUNK_RE = re.compile(r"(\d{6,10})(\.final)?\.chunk")


class SpoolFull(Exception):
    """Appending would push the spool past ``max_bytes``; nothing was written."""

    def __init__(self, root: Path, size_bytes: int, max_bytes: int, needed_bytes: int, n: int):
        super().__init__(
            f"episode spool {root} is full: it holds {size_bytes} bytes ({n} episodes waiting for "
            f"the store) and {needed_bytes} more bytes would exceed its limit of {max_bytes} "
            "bytes. Start the store or restore the connection to it (spooled episodes are "
            "delivered as soon as it answers), or raise --spool-max-bytes."
        )
        self.size_bytes = size_bytes
        self.max_bytes = max_bytes
        self.needed_bytes = needed_bytes


class SpoolLocked(Exception):
    """Another Spool (in this or another process) already owns this directory (``root``).

    The lock is an ``flock`` on ``ROOT/.lock``: it goes with the process that held it, so a
    restarted worker takes its spool back; the file names the holder's pid for the message."""

    def __init__(self, root: Path, message: str):
        super().__init__(message)
        self.root = root


@dataclass
class _Entry:
    sizes: dict[int, int] = field(default_factory=dict)
    """seq -> file size, bytes."""
    final_seq: int | None = None
    sealed_ns: int = 0
    """When the final chunk was spooled (file mtime, ns since the epoch): pending order."""


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the whole file or none of it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.rename(tmp, path)
    fsync_dir(path.parent)


def _chunk_name(seq: int, final: bool) -> str:
    return f"{seq:06d}.final.chunk" if final else f"{seq:06d}.chunk"


class Spool:
    """Chunks of episodes on disk until :meth:`mark_committed`; recovers its content at start."""

    def __init__(self, root: Path, max_bytes: int = 2 * 2**30):
        """Open (creating) the spool at ``root``; raises SpoolLocked if another Spool owns it.

        Recovery: ``.tmp`` leftovers are removed, ``trash/`` is emptied, unsealed episodes are
        moved to ``orphaned/`` (logged), sealed ones are pending again in their seal order.
        """
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self._episodes, self._rejected = self.root / "episodes", self.root / "rejected"
        self._orphaned, self._trash = self.root / "orphaned", self.root / "trash"
        for d in (self._episodes, self._rejected, self._orphaned, self._trash):
            d.mkdir(parents=True, exist_ok=True)
        self._lock_fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            holder = os.read(self._lock_fd, 32).decode(errors="replace").strip()
            os.close(self._lock_fd)
            by = f"process {holder}" if holder.isdigit() else "another process"
            by += " (this one)" if holder == str(os.getpid()) else ""
            raise SpoolLocked(
                self.root, f"spool {self.root} is in use by another Spool (held by {by})"
            ) from exc
        os.ftruncate(self._lock_fd, 0)
        os.pwrite(self._lock_fd, f"{os.getpid()}\n".encode(), 0)  # who holds it, for the message
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._index: dict[str, _Entry] = {}
        self._bytes = self._n_rejected = self._n_orphaned = 0
        self._recover()

    def close(self) -> None:
        """Release the directory lock; idempotent. The spool's content stays on disk."""
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def __enter__(self) -> Spool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _recover(self) -> None:
        for leftover in self._trash.iterdir():
            shutil.rmtree(leftover, ignore_errors=True)
        self._n_rejected = sum(1 for _ in self._rejected.iterdir())
        self._n_orphaned = sum(1 for _ in self._orphaned.iterdir())
        for ep_dir in sorted(self._episodes.iterdir()):
            try:
                check_id(ep_dir.name, "episode_id")
            except MessageError:
                log.warning("spool: ignoring %s (not an episode directory)", ep_dir)
                continue
            entry = self._scan(ep_dir)
            if entry.final_seq is None:
                self._move_aside(ep_dir.name, self._orphaned, "unsealed at start (actor restarted)")
                self._n_orphaned += 1
                continue
            self._index[ep_dir.name] = entry
            self._bytes += sum(entry.sizes.values())
        if self._index or self._n_orphaned:
            log.info(
                "spool %s recovered: %d sealed episodes (%d bytes) to deliver, %d orphaned, "
                "%d rejected",
                self.root,
                len(self._index),
                self._bytes,
                self._n_orphaned,
                self._n_rejected,
            )

    def _scan(self, ep_dir: Path) -> _Entry:
        entry = _Entry()
        for f in ep_dir.iterdir():
            if f.name.endswith(".tmp"):
                f.unlink()
                log.info("spool: removed partial write %s", f)
                continue
            m = _CHUNK_RE.fullmatch(f.name)
            if not m:
                log.warning("spool: ignoring unknown file %s", f)
                continue
            st = f.stat()
            entry.sizes[int(m.group(1))] = st.st_size
            if m.group(2):
                entry.final_seq, entry.sealed_ns = int(m.group(1)), st.st_mtime_ns
        return entry

    # --- writing -----------------------------------------------------------------------------
    def append(self, chunk: EpisodeChunk) -> None:
        """Spool one chunk durably (blocks on one fsync'd write).

        Idempotent per (episode_id, seq): a chunk already spooled with the same encoded size is
        a no-op. Raises SpoolFull before writing anything when it would exceed ``max_bytes``;
        ValueError when the chunk contradicts what is spooled (different content for a seq, a
        final chunk with lower seqs missing, a chunk after the final one).
        """
        self.append_episode([chunk])

    def append_episode(self, chunks: list[EpisodeChunk]) -> None:
        """Spool several chunks, all or none checked against the limit first; finals go last."""
        encoded = [(c, codec.encode(c)) for c in sorted(chunks, key=lambda c: (c.final, c.seq))]
        with self._write_lock:
            with self._lock:
                new = [(c, data) for c, data in encoded if self._check(c, len(data))]
                needed = sum(len(data) for _, data in new)
                if self._bytes + needed > self.max_bytes:
                    n = len(self._index)
                    raise SpoolFull(self.root, self._bytes, self.max_bytes, needed, n)
                self._check_order([c for c, _ in new])
            for c, data in new:
                self._write(c, data)

    def _check(self, chunk: EpisodeChunk, size: int) -> bool:
        """True when ``chunk`` is new; False for a duplicate; ValueError on a contradiction."""
        entry = self._index.get(self._safe_id(chunk.episode_id))
        if entry is None or chunk.seq not in entry.sizes:
            if entry is not None and entry.final_seq is not None and chunk.seq > entry.final_seq:
                raise ValueError(
                    f"episode {chunk.episode_id} ended at seq {entry.final_seq}, got {chunk.seq}"
                )
            return True
        if entry.sizes[chunk.seq] != size or (entry.final_seq == chunk.seq) != chunk.final:
            raise ValueError(
                f"episode {chunk.episode_id} seq {chunk.seq} already spooled with other content"
            )
        return False

    def _check_order(self, new: list[EpisodeChunk]) -> None:
        """A final chunk needs every lower seq spooled (now or earlier in this same call)."""
        keys = [(c.episode_id, c.seq) for c in new]
        if len(set(keys)) != len(keys):
            raise ValueError("the same (episode_id, seq) appears twice in one append")
        for c in new:
            if not c.final:
                continue
            entry = self._index.get(c.episode_id, _Entry())
            have = set(entry.sizes) | {x.seq for x in new if x.episode_id == c.episode_id}
            missing = sorted(set(range(c.seq)) - have)
            if missing:
                raise ValueError(
                    f"final chunk {c.seq} of episode {c.episode_id} arrived before seqs {missing}"
                )

    def _write(self, chunk: EpisodeChunk, data: bytes) -> None:
        ep_dir = self._episodes / chunk.episode_id
        if not ep_dir.is_dir():
            ep_dir.mkdir()
            fsync_dir(self._episodes)
        path = ep_dir / _chunk_name(chunk.seq, chunk.final)
        _write_atomic(path, data)
        with self._lock:
            entry = self._index.setdefault(chunk.episode_id, _Entry())
            entry.sizes[chunk.seq] = len(data)
            self._bytes += len(data)
            if chunk.final:
                entry.final_seq, entry.sealed_ns = chunk.seq, time.time_ns()

    # --- reading -----------------------------------------------------------------------------
    def pending(self) -> list[str]:
        """Sealed episode ids waiting for a commit ack, oldest seal first."""
        with self._lock:
            sealed = [(e.sealed_ns, i) for i, e in self._index.items() if e.final_seq is not None]
        return [i for _, i in sorted(sealed)]

    def seqs(self, episode_id: str) -> tuple[list[int], int | None]:
        """(spooled seqs ascending, final seq or None) of one episode; KeyError when unknown."""
        with self._lock:
            entry = self._index[self._safe_id(episode_id)]
            return sorted(entry.sizes), entry.final_seq

    def read(self, episode_id: str, seq: int) -> bytes:
        """Encoded bytes of one spooled chunk; KeyError when it is not spooled."""
        seqs, final_seq = self.seqs(episode_id)
        if seq not in seqs:
            raise KeyError(f"episode {episode_id} has no spooled seq {seq}")
        return (self._episodes / episode_id / _chunk_name(seq, seq == final_seq)).read_bytes()

    def chunks(self, episode_id: str) -> list[tuple[int, bytes]]:
        """(seq, encoded bytes) of every spooled chunk of one episode, ascending (all in memory)."""
        return [(s, self.read(episode_id, s)) for s in self.seqs(episode_id)[0]]

    # --- ending an entry ---------------------------------------------------------------------
    def mark_committed(self, episode_id: str) -> None:
        """The store committed the episode: remove its files (atomically, then deleted)."""
        doomed = self._move_aside(self._safe_id(episode_id), self._trash, reason=None)
        shutil.rmtree(doomed, ignore_errors=True)
        self._forget(episode_id)

    def mark_rejected(self, episode_id: str, reason: str) -> Path:
        """Move the episode to ``rejected/`` with ``reason.txt``; returns its new directory."""
        dest = self._move_aside(self._safe_id(episode_id), self._rejected, reason)
        self._forget(episode_id)
        with self._lock:
            self._n_rejected += 1
        return dest

    def _forget(self, episode_id: str) -> None:
        with self._lock:
            entry = self._index.pop(episode_id, None)
            if entry is not None:
                self._bytes -= sum(entry.sizes.values())

    def _move_aside(self, episode_id: str, dest_root: Path, reason: str | None) -> Path:
        """Rename ``episodes/<id>`` into ``dest_root`` (a unique name), optionally with a reason."""
        dest = dest_root / episode_id
        n = 1
        while dest.exists():
            n += 1
            dest = dest_root / f"{episode_id}~{n}"
        os.rename(self._episodes / episode_id, dest)
        fsync_dir(dest_root)
        fsync_dir(self._episodes)
        if reason is not None:
            _write_atomic(dest / "reason.txt", reason.encode("utf-8", "replace"))
        return dest

    @staticmethod
    def _safe_id(episode_id: str) -> str:  # checked again before it becomes a path
        return check_id(episode_id, "episode_id")

    # --- telemetry ---------------------------------------------------------------------------
    def size_bytes(self) -> int:
        """Bytes of chunks under ``episodes/`` (what ``max_bytes`` limits)."""
        with self._lock:
            return self._bytes

    def stats(self) -> dict:
        """Counts for telemetry and ``autoil status``; cheap (no disk access)."""
        with self._lock:
            sealed = sum(1 for e in self._index.values() if e.final_seq is not None)
            return {
                "root": str(self.root),
                "bytes": self._bytes,
                "max_bytes": self.max_bytes,
                "fill": self._bytes / self.max_bytes,
                "pending_episodes": sealed,
                "unsealed_episodes": len(self._index) - sealed,
                "chunks": sum(len(e.sizes) for e in self._index.values()),
                "rejected_episodes": self._n_rejected,
                "orphaned_episodes": self._n_orphaned,
            }
