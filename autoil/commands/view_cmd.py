"""``autoil view``: play one stored episode into Rerun (images, trajectory, actions, tag).

    autoil view runs/store/episodes/Lift/ID.mcap --spawn
    autoil view EPISODE_ID --root STORE --save ep.rrd
    autoil view EPISODE_ID --connect tcp/H:7447 --web      (fetched from a running store)

An argument that is a file is read as an episode file; otherwise it is an episode id, looked up
in ``--root`` (offline, with its tags) or fetched from the store over the bus.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging


def build_parser() -> argparse.ArgumentParser:
    from telemetry.sinks import add_sink_flags

    p = argparse.ArgumentParser(prog="autoil view", description=__doc__.split("\n\n")[0])
    p.add_argument("episode", help="an episode file (.mcap) or an episode id")
    p.add_argument("--root", help="store root or folder of episode files to look the id up in")
    add_sink_flags(p)
    add_bus_flags(p)
    return p


def load(args: argparse.Namespace) -> tuple[object, list[dict]]:
    """(Episode, its tag rows) from a file, a store root or the bus."""
    from episodes.format import read_episode

    if Path(args.episode).is_file():
        return read_episode(Path(args.episode)), []
    if args.root:
        from success.store_root import StoreRoot

        store = StoreRoot(args.root)
        refs = [r for r in store.episodes() if r.episode_id == args.episode]
        if not refs:
            raise FileNotFoundError(f"episode {args.episode} is not in {args.root}")
        tags = [
            {"label": t.label, "detector": t.detector, "score": t.score}
            for t in store.tags()
            if t.episode_id == args.episode
        ]
        return store.read(refs[0]), tags
    from bus.session import Bus
    from episodes.store_client import fetch_episode

    with Bus(resolve(args).bus, "view", f"view-{args.episode[:40]}") as bus:
        return fetch_episode(bus, args.episode), []


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    from telemetry.episode_view import log_episode
    from telemetry.sinks import close_recording, open_recording

    try:
        episode, tags = load(args)
        rec = open_recording(args, f"episode-{episode.meta.episode_id}")
    except (BusError, ConfigError, MessageError, OSError, ValueError) as exc:
        print(f"autoil view: {exc}", file=sys.stderr)
        return 2
    try:
        log_episode(rec, episode, tags)
    finally:
        close_recording(rec)
    m = episode.meta
    print(
        f"autoil view: {m.episode_id} ({m.task}, {m.source}, {m.n_steps} steps) logged", flush=True
    )
    return 0
