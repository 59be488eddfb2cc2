"""The ``autoil episodes list|show|verify|reindex`` subcommands (dispatched by
:mod:`autoil.commands.episodes_cmd`).

``list``, ``show`` and ``verify`` take a store root or any folder of episode files
(:mod:`replay_store.offline`); ``reindex`` needs a store root."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from bus.errors import MessageError
from bus.messages import EpisodeQuery
from episodes.folders import HOW_TO_ADOPT, NotEpisodesError, is_store_root
from episodes.format import read_episode
from replay_store.config import Layout
from replay_store.durable import StoreLocked
from replay_store.index import meta_of_row
from replay_store.offline import (
    OfflineIndex,
    Unreadable,
    add_skip_flag,
    open_index,
    unreadable_mode,
)
from replay_store.rebuild import episode_files, reindex, sha256_file

ROOT_HELP = "store root, or any folder of episode files (episodes.folders)"


def fail(name: str, message: str) -> NoReturn:
    """A usage or input error of ``autoil episodes NAME``: one line on stderr, exit 2 (as every
    command's usage and input errors)."""
    print(f"autoil episodes {name}: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def _parser(name: str, doc: str, root_help: str = ROOT_HELP) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"autoil episodes {name}", description=doc)
    p.add_argument("--root", required=True, type=Path, help=root_help)
    return p


@contextmanager
def _open_index(root: Path, name: str, unreadable: Unreadable = "error") -> Iterator[OfflineIndex]:
    try:
        with open_index(root, unreadable) as off:
            yield off
    except NotEpisodesError as exc:
        fail(name, str(exc))


def _query(args: argparse.Namespace) -> EpisodeQuery:
    try:
        return EpisodeQuery(
            task=args.task,
            source=args.source,
            round=args.round,
            label=args.label,
            policy_version=args.policy_version,
            since_unix_ns=args.since_ns,
            until_unix_ns=args.until_ns,
            offset=args.offset,
            limit=args.limit,
        )
    except MessageError as exc:
        fail("list", str(exc))


def list_main(argv: list[str]) -> int:
    p = _parser("list", "List indexed episodes, oldest commit first.")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    filters = [
        ("--task", str),
        ("--source", str),
        ("--round", int),
        ("--label", str),
        ("--policy-version", str),
        ("--since-ns", int),
        ("--until-ns", int),
    ]
    for flag, tp in filters:
        p.add_argument(flag, type=tp)
    p.add_argument("--offset", type=int, default=0)
    p.add_argument("--limit", type=int, default=10_000)
    add_skip_flag(p)
    args = p.parse_args(argv)
    with _open_index(args.root, "list", unreadable_mode(args)) as off:
        rows, total = off.index.query(_query(args))
    if args.json:
        for row in rows:
            print(json.dumps(row, sort_keys=True))
        return 0
    print(f"{'EPISODE':<32} {'TASK':<12} {'SOURCE':<10} {'RND':>3} {'STEPS':>6} {'LABEL':<8} PATH")
    for r in rows:
        label = (r["latest_tag"] or {}).get("label", "-")
        print(
            f"{r['episode_id']:<32} {r['task']:<12} {r['source']:<10} {r['round']:>3} "
            f"{r['n_steps']:>6} {label:<8} {r['path']}"
        )
    print(f"({len(rows)} of {total})")
    return 0


def show_main(argv: list[str]) -> int:
    p = _parser("show", "Show one episode: metadata, tag history, steps, keys and shapes.")
    p.add_argument("episode_id")
    add_skip_flag(p)
    args = p.parse_args(argv)
    with _open_index(args.root, "show", unreadable_mode(args)) as off:
        row, tags = off.index.episode(args.episode_id), off.index.tags(args.episode_id)
    if row is None:
        print(f"autoil episodes show: no episode {args.episode_id!r}", file=sys.stderr)
        return 1
    out: dict[str, Any] = {"index": row, "tags": tags}
    try:
        ep = read_episode(Path(args.root) / row["path"])
        s = ep.steps
        arrays = {f"obs/{k}": v for k, v in s.obs.items()} | {"action": s.actions}
        arrays |= {"state": s.states} if s.states is not None else {}
        arrays |= {"reward": s.rewards} if s.rewards is not None else {}
        out["steps"] = s.n_steps
        out["arrays"] = {
            k: {"dtype": v.dtype.str, "shape": list(v.shape)} for k, v in arrays.items()
        }
        out["initial_state"] = ep.initial_state is not None
    except MessageError as exc:
        out["error"] = str(exc)
    print(json.dumps(out, indent=1, sort_keys=True))
    return 0 if "error" not in out else 1


def _verify_row(root: Path, row: dict[str, Any]) -> list[str]:
    eid, path = row["episode_id"], root / row["path"]
    if not path.exists():
        return [f"{eid}: file {row['path']} is missing"]
    problems = []
    try:
        ep = read_episode(path)
        if ep.meta != meta_of_row(row):
            problems.append(f"{eid}: file metadata differs from the index")
    except MessageError as exc:
        problems.append(f"{eid}: {exc}")
    recorded = row["sha256"]  # "" for a folder's rows: nothing was recorded to check against
    if path.stat().st_size != row["size_bytes"] or (recorded and sha256_file(path) != recorded):
        problems.append(f"{eid}: size or sha256 differs from the index")
    return problems


def verify_main(argv: list[str]) -> int:
    p = _parser("verify", "Check every episode and checkpoint file against the index.")
    args = p.parse_args(argv)
    root, problems = Path(args.root), []
    with _open_index(root, "verify", "report") as off:  # its problems include them
        index = off.index
        problems += off.unreadable
        rows, _ = index.query(EpisodeQuery(limit=10_000))
        offset = 0
        while rows:
            for row in rows:
                problems += _verify_row(root, row)
            offset += len(rows)
            rows, _ = index.query(EpisodeQuery(offset=offset, limit=10_000))
        indexed = {r["path"] for r in [index.episode(e) for e in index.episode_ids()] if r}
        for ck in index.checkpoints():
            path = root / ck["path"]
            if not path.exists() or sha256_file(path) != ck["sha256"]:
                problems.append(f"checkpoint {ck['policy']}.{ck['version']}: missing or bad sha256")
    layout = Layout(root)
    problems += [
        f"{layout.relative(f)}: not in the index"
        for f in episode_files(layout)
        if layout.relative(f) not in indexed
    ]
    problems += [
        f"{layout.relative(f)}: leftover partial file"
        for f in root.rglob("*.partial")
        if layout.quarantine_dir not in f.parents
    ]
    for line in problems:
        print(line)
    print(f"verify: {offset} episode(s), {len(problems)} problem(s)")
    return 1 if problems else 0


def reindex_main(argv: list[str]) -> int:
    p = _parser(
        "reindex",
        "Rebuild index.sqlite from the files and tags.jsonl (store stopped).",
        "store root (a folder of episode files has no index to rebuild)",
    )
    args = p.parse_args(argv)
    root = Path(args.root)
    if not root.is_dir():  # a typo must not become a new, empty store
        fail("reindex", f"{root}: no such directory (want a store root: a folder with episodes/)")
    if not is_store_root(root):
        if any(root.rglob("*.mcap")):
            fail(
                "reindex",
                f"{root} is a folder of episode files, not a store root; make one "
                f"from it with: {HOW_TO_ADOPT}",
            )
        fail("reindex", f"{root} is not a store root (no episodes/ folder): nothing to reindex")
    try:
        report = reindex(Path(args.root))
    except StoreLocked as exc:
        fail("reindex", str(exc))
    for rel in report.quarantined:
        print(f"quarantined {rel}")
    for line in report.problems:
        print(f"problem: {line}")
    print(
        f"reindex: {report.episodes} episode(s), {report.tags} tag(s), "
        f"{report.checkpoints} checkpoint(s), {len(report.quarantined)} quarantined"
    )
    return 0
