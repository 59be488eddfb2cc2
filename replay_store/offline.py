"""The index of an offline ``--root``: a store root's ``index.sqlite`` or one built for a folder.

``autoil episodes list|show|verify|export`` query an :class:`replay_store.index.Index`. A store root
has one (``autoil episodes reindex`` rebuilds it). A folder of episode files
(:mod:`episodes.folders`) has none, so :func:`open_index` builds a throw-away one in a temporary
directory from the files' metadata (paths relative to the folder, commit time = file mtime) and
``FOLDER/tags.jsonl`` when present; the folder itself is only read, and only the files'
metadata (no hashing: a folder has no recorded sha256 to check, so its rows carry ``""``).

One rule for a folder's files that are not valid episodes (truncated, garbage, an id twice): an
error naming them (``unreadable="error"``, what every command does by default), or, with
``--skip-unreadable`` (``"skip"``), left out and listed on stderr; ``verify`` (``"report"``)
reports them itself. They are in :attr:`OfflineIndex.unreadable` either way.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from bus.messages import EpisodeQuery
from episodes.folders import NotEpisodesError, check_root, episode_files, is_store_root
from episodes.format import EpisodeFileError, read_meta
from replay_store.config import Layout
from replay_store.index import Index
from replay_store.rebuild import TagLog


@dataclass
class OfflineIndex:
    index: Index
    folder: bool
    """True when ``--root`` is a folder of episode files (the index is temporary)."""
    unreadable: list[str] = field(default_factory=list)
    """Folder files left out: ``"REL: why"``."""


Unreadable = Literal["error", "skip", "report"]


def add_skip_flag(p: argparse.ArgumentParser) -> None:
    """``--skip-unreadable``: the opt-in to leave a folder's unreadable files out."""
    p.add_argument(
        "--skip-unreadable",
        action="store_true",
        help="leave a folder's unreadable episode files out, each listed on stderr (default: "
        "an error naming them)",
    )


def unreadable_mode(args: argparse.Namespace) -> Unreadable:
    """What a command given :func:`add_skip_flag`'s flag does with unreadable files."""
    return "skip" if args.skip_unreadable else "error"


@contextmanager
def open_index(root: str | Path, unreadable: Unreadable = "error") -> Iterator[OfflineIndex]:
    """The index of ``root`` (see the module doc). NotEpisodesError when ``root`` is neither a
    store root nor a folder of episode files, or a store root without ``index.sqlite``, or (with
    ``unreadable="error"``) a folder holds files that are not valid episodes."""
    root = check_root(root)
    if is_store_root(root):
        path = Layout(root).index_path
        if not path.exists():
            raise NotEpisodesError(
                f"no index at {path} (try: autoil episodes reindex --root {root})"
            )
        with Index(path) as index:
            yield OfflineIndex(index, folder=False)
        return
    with tempfile.TemporaryDirectory(prefix="autoil-folder-index-") as tmp:
        with Index(Path(tmp) / "index.sqlite") as index:
            out = OfflineIndex(index, folder=True)
            seen: dict[str, str] = {}
            for f in episode_files(root):
                rel = str(f.relative_to(root))
                try:
                    meta = read_meta(f)
                except EpisodeFileError as exc:
                    out.unreadable.append(f"{rel}: {exc}")
                    continue
                if meta.episode_id in seen:
                    out.unreadable.append(
                        f"{rel}: episode {meta.episode_id} again (first: "
                        f"{seen[meta.episode_id]}); left out"
                    )
                    continue
                seen[meta.episode_id] = rel
                st = f.stat()
                index.add_episode(meta, rel, st.st_size, "", st.st_mtime_ns)
            if out.unreadable and unreadable == "error":
                listed = "; ".join(out.unreadable[:5])
                more = f" (and {len(out.unreadable) - 5} more)" if len(out.unreadable) > 5 else ""
                raise NotEpisodesError(
                    f"{root}: {len(out.unreadable)} file(s) are not readable episodes: "
                    f"{listed}{more}. Move or delete them, or pass --skip-unreadable to leave "
                    "them out"
                )
            if unreadable == "skip":
                for line in out.unreadable:
                    print(f"skipped {line}", file=sys.stderr, flush=True)
            for tag, received_ns in TagLog(root / "tags.jsonl").read():
                index.add_tag(tag, received_ns)
            yield out


def query_all(index: Index, query: EpisodeQuery, page: int = 10_000) -> list[dict[str, Any]]:
    """Every row matching ``query`` (paged past the query limit), oldest commit first."""
    rows: list[dict[str, Any]] = []
    while True:
        got, total = index.query(replace(query, offset=len(rows), limit=page))
        rows += got
        if not got or len(rows) >= total:
            return rows
