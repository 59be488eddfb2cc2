"""``autoil episodes import --format mcap``: a folder of episode files -> a store.

    autoil episodes import --format mcap FOLDER --root STORE       # offline, the store stopped
    autoil episodes import --format mcap FOLDER --connect tcp/HOST:7447

Turns a folder of autoil episode files (``autoil demo --out DIR``, a copy, an export of another
store) into episodes of a store root: each file below FOLDER is read and validated first (one bad
file: nothing is written, exit 2, naming it), then written to ``STORE/episodes/<task>/<id>.mcap``
and indexed (or sent to a running store, which must commit it). Episodes are kept as they are (id,
source, round, seed...); an id the store root already has is skipped and reported. With
``--root``, the folder's ``tags.jsonl`` (``autoil label`` on the folder) is appended to the store's
tag log and index. Progress on stderr, one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from autoil.formats.import_sink import BusTarget, RootTarget, run_import
from bus.errors import MessageError
from bus.flags import add_bus_flags
from episodes.folders import episode_files
from episodes.format import read_episode
from replay_store.rebuild import TagLog


def import_folder(args: argparse.Namespace) -> dict:
    folder = Path(args.folder)
    files = episode_files(folder)
    metas = {}
    for f in files:
        meta = read_episode(f).meta  # validates every array, not only the metadata
        if meta.episode_id in metas:
            raise MessageError(f"{f}: episode {meta.episode_id} is in the folder twice")
        metas[meta.episode_id] = f
    target = RootTarget(args.root) if args.root else BusTarget(args)
    imported, already = [], []
    with target:
        known = target.index.episode_ids() if isinstance(target, RootTarget) else set()
        for eid, f in metas.items():
            if eid in known:
                already.append(eid)
                continue
            ep = read_episode(f)
            target.put(ep)
            imported.append(eid)
            print(
                f"{f.relative_to(folder)} -> {ep.meta.task}/{eid} ({ep.meta.n_steps} steps, "
                f"{ep.meta.source})",
                file=sys.stderr,
                flush=True,
            )
        tags = 0
        if isinstance(target, RootTarget):
            log = TagLog(target.layout.tags_log)
            for tag, received_ns in TagLog(folder / "tags.jsonl").read():
                if tag.episode_id in metas:
                    log.append(tag, received_ns or time.time_ns())
                    target.index.add_tag(tag, received_ns)
                    tags += 1
    return {
        "folder": str(folder),
        "imported": len(imported),
        "already_there": already,
        "tags": tags,
        "target": target.describe(),
        "episode_ids": imported,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="autoil episodes import --format mcap", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("folder", type=Path, metavar="FOLDER")
    p.add_argument("--format", required=True, choices=("mcap",))
    p.add_argument("--root", type=Path, help="store directory (offline; the store stopped)")
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_import(args, lambda: import_folder(args), ())
