"""Directory durability and the store root's lock.

- :func:`fsync_dir` / :class:`DurableDirs`: a new file's name is durable only once the directory
  holding it is fsynced, and a new directory's name only once *its* parent is. ``DurableDirs``
  creates the directories a write needs, from the store root down, and fsyncs the parent of each
  one (and the directory itself) before the write goes on; directories already made durable by
  this process are remembered, so the steady state costs nothing.
- :class:`StoreLock`: an exclusive ``flock`` on ``ROOT/store.lock``, held for the life of a
  store (or a reindex), so two stores never run on one root. The kernel releases it when the
  holder dies (even by SIGKILL); the file names the holder (pid, host, start time) for the error.
"""

from __future__ import annotations

import fcntl
import os
import socket
import threading
import time
from pathlib import Path

from episodes.format import fsync_dir

LOCK_NAME = "store.lock"


class DurableDirs:
    """Makes directories under ``root`` exist *durably* (thread-safe; per-process memory)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._done: set[Path] = set()
        self._lock = threading.Lock()

    def ensure(self, directory: Path) -> None:
        """Create ``directory`` and any missing parent up to (and including) the root, then fsync
        each one and its parent; a directory already ensured by this object is skipped.

        Raises OSError (disk error) and ValueError (``directory`` outside the root).
        """
        directory = Path(directory)
        if directory != self.root and self.root not in directory.parents:
            raise ValueError(f"{directory} is not under the store root {self.root}")
        chain = [directory, *directory.parents]
        chain = chain[: chain.index(self.root) + 1][::-1]  # root first
        for d in chain:
            with self._lock:
                if d in self._done:
                    continue
            d.mkdir(parents=d == self.root, exist_ok=True)
            try:  # the parent holds d's name (above the root too: a new root must survive)
                fsync_dir(d.parent)
            except PermissionError:
                if d != self.root:  # only the root's parent may be someone else's, unreadable
                    raise
            fsync_dir(d)
            with self._lock:
                self._done.add(d)


class StoreLocked(Exception):
    """Another store (or reindex) holds the lock on this root; the message names the holder."""

    def __init__(self, root: Path, holder: str):
        by = f" ({holder})" if holder else ""
        super().__init__(
            f"store root {root} is in use by another store{by}: two stores must never share a "
            "root. Stop that one first, or give this one its own --root."
        )
        self.root = Path(root)
        self.holder = holder


class StoreLock:
    """``flock(LOCK_EX | LOCK_NB)`` on ``root/store.lock``; raises StoreLocked when taken.

    Creates ``root`` (durably) if missing. Release with :meth:`release` (or ``with``); the
    kernel releases it anyway when the process ends. Two ``StoreLock`` of one root conflict even
    inside one process (the lock belongs to the open file, not to the process).
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self.path = self.root / LOCK_NAME
        DurableDirs(self.root).ensure(self.root)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
            os.close(fd)
            raise StoreLocked(self.root, holder) from None
        except BaseException:
            os.close(fd)
            raise
        host = socket.gethostname()
        started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on host {host}, since {started}\n".encode(), 0)
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Unlock and close (idempotent). The file stays: it is the lock's name, not its state."""
        fd, self._fd = self._fd, None
        if fd is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> StoreLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
