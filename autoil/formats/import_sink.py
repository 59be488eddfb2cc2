"""Where ``autoil episodes import`` puts episodes, for every ``--format``: an offline store root
(:class:`RootTarget`) or a running store (:class:`BusTarget`), and :func:`run_import`, the
commands' shared ``main`` tail (exactly one of ``--root`` / ``--connect``; errors as exit 2 with
the message on stderr; the summary as one JSON line on stdout)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus.errors import BusError, MessageError
from bus.flags import resolve
from bus.session import Bus
from episodes.format import Episode, write_episode
from episodes.store_client import send_episode
from replay_store.config import Layout
from replay_store.durable import StoreLock, StoreLocked
from replay_store.index import Index
from replay_store.rebuild import index_episode_file


class ImportRefused(RuntimeError):
    """The running store did not commit an imported episode."""


class RootTarget:
    """An offline store root: each episode written atomically, then indexed (store stopped).

    Holds the root's lock (``replay_store.durable.StoreLock``, the one a serving store and
    ``autoil episodes reindex`` take) from ``__enter__`` to ``__exit__``: StoreLocked, before
    anything is written, while a store serves that root (import through it with ``--connect``)
    or another offline import or reindex runs on it."""

    def __init__(self, root: Path):
        self.layout = Layout(Path(root))
        self.index: Index | None = None
        self.lock: StoreLock | None = None

    def __enter__(self) -> RootTarget:
        self.lock = StoreLock(self.layout.root)
        try:
            self.layout.make_dirs()
            self.index = Index(self.layout.index_path)
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.index is not None:
                self.index.close()
        finally:
            if self.lock is not None:
                self.lock.release()

    def put(self, ep: Episode) -> None:
        assert self.index is not None, "use RootTarget in a with block"
        path = self.layout.episode(ep.meta.task, ep.meta.episode_id)
        write_episode(path, ep)
        index_episode_file(self.layout, self.index, path, time.time_ns())

    def describe(self) -> dict[str, Any]:
        return {"root": str(self.layout.root)}


class BusTarget:
    """A running store: each episode sent with ``send_episode`` and required to commit."""

    def __init__(self, args: argparse.Namespace):
        self.cfg = resolve(args).bus
        self.bus: Bus | None = None

    def __enter__(self) -> BusTarget:
        self.bus = Bus(self.cfg, "import", f"import-{os.getpid()}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bus is not None:
            self.bus.close()

    def put(self, ep: Episode) -> None:
        assert self.bus is not None, "use BusTarget in a with block"
        ack = send_episode(self.bus, ep)
        if ack.status != "committed":
            raise ImportRefused(
                f"the store did not commit {ep.meta.episode_id}: {ack.status} {ack.reason}"
            )

    def describe(self) -> dict[str, Any]:
        return {"store": list(self.cfg.connect or self.cfg.listen)}


def run_import(
    args: argparse.Namespace,
    run: Callable[[], dict[str, Any]],
    errors: tuple[type[BaseException], ...],
) -> int:
    """Check the target flags, call ``run`` and report: 0 with the JSON summary, 2 with the
    error (``errors`` plus bus, message, OS and refusal errors, and a ``--root`` that a store
    serves: StoreLocked)."""
    if bool(args.root) == bool(args.connect or args.listen):
        print(
            "autoil episodes import: give either --root DIR or --connect ENDPOINT", file=sys.stderr
        )
        return 2
    try:
        summary = run()
    except StoreLocked as exc:
        print(
            f"autoil episodes import: {exc} To import while it serves, give --connect ENDPOINT "
            "instead of --root.",
            file=sys.stderr,
        )
        return 2
    except (*errors, BusError, MessageError, OSError, ImportRefused) as exc:
        print(f"autoil episodes import: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0
