"""``autoil episodes export|import --format lerobot``: autoil episodes <-> a LeRobot dataset.

    autoil episodes export --format lerobot --root STORE --out DATASET \\
        [--task Lift] [--source autonomous] [--label success] [--round 1] [--run RUN] [--keymap F]
    autoil episodes import --format lerobot DATASET --root STORE [--task Lift] [--source human]
    autoil episodes import --format lerobot DATASET --connect tcp/HOST:7447

The dataset is LeRobot's v3.0 layout (lerobot 0.4.4's ``LeRobotDataset``), written and read by
:mod:`autoil.formats.lerobot_format` (pyarrow + PyAV: lerobot itself cannot share autoil's torch
pin, see docs/formats.md); features and per-episode columns follow the key map
(:mod:`autoil.formats.lerobot_map`, ``autoil/formats/lerobot_keymap.toml``). Export: every matching
episode of a store root or folder (0-step ones skipped), all at one control rate (LeRobot's integer
``fps``), held in memory while the dataset is written (so: thousands of low-dim or hundreds of image
episodes per call; narrow with the filters). Import: the whole dataset is read and every episode
checked against the target cell first — its action size, and every observation it has must be one
the cell makes, in the cell's shape (a simulator cell built for ``--task`` without a renderer; its
cameras checked by name; ``--no-sim``: no check) — so a dataset that does not fit writes nothing;
then each episode is written (``--root``, store stopped) or sent (``--connect``). Episodes exported
by autoil come back with their ids, metadata, tags, states and initial states; an id the root
already has is skipped. Exit status 0, or 2 with the reason on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

from actors.collect import cell_config_from_json, new_episode_id
from autoil.formats.import_sink import BusTarget, RootTarget, run_import
from autoil.formats.lerobot_format import LeRobotFormatError, write_dataset
from autoil.formats.lerobot_map import (
    KeyMap,
    Target,
    dim_names,
    from_lerobot,
    load_keymap,
    to_lerobot,
)
from autoil.formats.lerobot_read import read_dataset
from bus.errors import MessageError
from bus.flags import add_bus_flags
from bus.keys import check_id
from bus.messages import SOURCES, EpisodeQuery, Tag
from episodes.format import read_episode
from replay_store.offline import (
    Unreadable,
    add_skip_flag,
    open_index,
    query_all,
    unreadable_mode,
)
from replay_store.rebuild import TagLog

_TAG_FIELDS = [f.name for f in dataclasses.fields(Tag)]
KEYMAP_NAME = "autoil/formats/lerobot_keymap.toml, shipped in the package"


def export_lerobot(
    root: Path,
    out: Path,
    query: EpisodeQuery,
    km: KeyMap,
    *,
    vcodec: str = "libsvtav1",
    crf: int = 30,
    unreadable: Unreadable = "error",
) -> dict[str, Any]:
    """Write the matching episodes of ``root`` to the dataset directory ``out`` (a folder's
    unreadable files: an error, or with ``unreadable="skip"`` left out and listed on stderr)."""
    root, out = Path(root), Path(out)
    if out.exists():
        raise LeRobotFormatError(f"{out} exists; a dataset is written to a new directory")
    eps, skipped, rates, robots = [], [], set(), set()
    with open_index(root, unreadable) as off:
        rows = query_all(off.index, query)
        for row in rows:
            if row["n_steps"] == 0:
                skipped.append(row["episode_id"])
                continue
            ep = read_episode(root / row["path"])
            tags = [
                {k: t[k] for k in (*_TAG_FIELDS, "received_ns")}
                for t in off.index.tags(row["episode_id"])
            ]
            eps.append((ep, to_lerobot(ep, km, tags)))
            rates.add(ep.meta.control_hz)
            if "cell_config" in ep.meta.extra:
                robots.add(cell_config_from_json(ep.meta.extra["cell_config"]).robot.lower())
    if not eps:
        raise LeRobotFormatError(f"no episode with steps in {root} matches the filters")
    if len(rates) != 1 or not float(min(rates)).is_integer():
        raise LeRobotFormatError(
            f"the episodes were recorded at {sorted(rates)} Hz; a LeRobot "
            "dataset has one integer fps (narrow the export)"
        )
    fps = int(min(rates))
    print(
        f"writing {len(eps)} episodes ({sum(e.meta.n_steps for e, _ in eps)} frames) to {out}",
        file=sys.stderr,
        flush=True,
    )
    started = time.monotonic()
    info = write_dataset(
        out,
        [le for _, le in eps],
        fps=fps,
        robot_type=robots.pop() if len(robots) == 1 else None,
        names=dim_names(eps[0][0], km),
        vcodec=vcodec,
        crf=crf,
    )
    return {
        "out": str(out),
        "format": "lerobot",
        "codebase_version": info["codebase_version"],
        "episodes": len(eps),
        "frames": info["total_frames"],
        "fps": fps,
        "skipped_empty": skipped,
        "seconds": round(time.monotonic() - started, 1),
        "features": sorted(info["features"]),
    }


def _target(args: argparse.Namespace, le_eps: list, fps: int) -> Target:
    """The cell the episodes must fit (built in the simulator unless --no-sim)."""
    base = Target(task=args.task, source=args.source, cell=args.cell, run_id=args.run_id)
    if args.no_sim:
        return base
    first = le_eps[0]
    meta_json = first.columns.get("autoil/meta")
    extra = json.loads(json.loads(meta_json)["extra"]) if meta_json else {}
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    if "cell_config" in extra:
        cfg = cell_config_from_json(extra["cell_config"])
        cfg = dataclasses.replace(cfg, task=args.task) if args.task else cfg
    elif args.task:
        km = load_keymap(args.keymap)
        cams = sorted(
            k[len(km.image_prefix) :] for k in first.videos if k.startswith(km.image_prefix)
        )
        hw = next(iter(first.videos.values())).shape[1:3] if first.videos else (84, 84)
        cfg = SimCellConfig(
            task=args.task,
            control_hz=float(fps),
            cameras=tuple(cams),
            camera_hw=tuple(int(x) for x in hw),
        )
    else:
        raise ValueError(
            "the dataset was not exported by autoil: pass --task (the robosuite "
            "task its episodes fit) or --no-sim"
        )
    try:  # no renderer: the cameras' observations are (H, W, 3) uint8 by construction
        cell = RobosuiteCell(dataclasses.replace(cfg, cameras=()))
    except Exception as exc:  # robosuite raises bare Exceptions for unknown envs
        raise ValueError(f"cannot build a {cfg.task!r} cell to check the dataset ({exc})") from exc
    try:
        spec = {k: (tuple(shape), dtype) for k, (shape, dtype) in cell.obs_spec.items()}
        known = set(cell.env.sim.model.camera_names)
        unknown = [c for c in cfg.cameras if c not in known]
        if unknown:
            raise ValueError(
                f"the {cfg.task!r} cell has no camera {unknown[0]!r} (its cameras: "
                f"{sorted(known)}); rename the video in the key map"
            )
        spec |= {f"{c}_image": ((*cfg.camera_hw, 3), "uint8") for c in cfg.cameras}
        return dataclasses.replace(
            base, task=args.task or cfg.task, obs_spec=spec, action_dim=cell.action_dim
        )
    finally:
        cell.close()


def import_lerobot(args: argparse.Namespace) -> dict[str, Any]:
    km = load_keymap(args.keymap)
    info, le_eps = read_dataset(Path(args.dataset))
    if not le_eps:
        raise LeRobotFormatError(f"{args.dataset} has no episodes")
    fps = int(info["fps"])
    target = _target(args, le_eps, fps)
    # every episode converted and checked before the first is written
    converted = [
        from_lerobot(le, km, target, fps, i, new_episode_id(target.cell))
        for i, le in enumerate(le_eps)
    ]
    sink = RootTarget(args.root) if args.root else BusTarget(args)
    imported, already, n_tags = [], [], 0
    with sink:
        known = sink.index.episode_ids() if isinstance(sink, RootTarget) else set()
        log = TagLog(sink.layout.tags_log) if isinstance(sink, RootTarget) else None
        for ep, tags in converted:
            if ep.meta.episode_id in known:
                already.append(ep.meta.episode_id)
                continue
            sink.put(ep)
            imported.append(ep.meta.episode_id)
            for row in tags if log is not None else ():
                tag = Tag(**{k: row[k] for k in _TAG_FIELDS})
                log.append(tag, int(row["received_ns"]))
                sink.index.add_tag(tag, int(row["received_ns"]))
                n_tags += 1
            print(
                f"{ep.meta.episode_id}: {ep.meta.task}, {ep.meta.source}, {ep.meta.n_steps} steps",
                file=sys.stderr,
                flush=True,
            )
    return {
        "dataset": str(args.dataset),
        "imported": len(imported),
        "already_there": already,
        "tags": n_tags,
        "checked_against_cell": target.obs_spec is not None,
        "target": sink.describe(),
        "episode_ids": imported,
    }


def _filters(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task")
    p.add_argument("--source", choices=SOURCES)
    p.add_argument("--label", choices=("success", "failure", "error", "untagged"))
    p.add_argument("--round", type=int)
    p.add_argument("--run", dest="run_id", help="run id (autoil run's)")


def export_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="autoil episodes export --format lerobot", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--root", required=True, type=Path, help="store root or folder of episodes")
    p.add_argument("--format", required=True, choices=("lerobot",))
    p.add_argument("--out", required=True, type=Path, metavar="DATASET", help="new directory")
    _filters(p)
    p.add_argument("--keymap", type=Path, help=f"key map TOML (default {KEYMAP_NAME})")
    p.add_argument("--vcodec", default="libsvtav1", help="video codec (LeRobot's default)")
    p.add_argument("--crf", type=int, default=30, help="video quality (lower: better, larger)")
    add_skip_flag(p)
    args = p.parse_args(argv)
    try:
        query = EpisodeQuery(
            task=args.task,
            source=args.source,
            label=args.label,
            round=args.round,
            run_id=args.run_id,
        )
        summary = export_lerobot(
            args.root,
            args.out,
            query,
            load_keymap(args.keymap),
            vcodec=args.vcodec,
            crf=args.crf,
            unreadable=unreadable_mode(args),
        )
    except (LeRobotFormatError, MessageError, OSError, ValueError) as exc:
        print(f"autoil episodes export: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


def import_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="autoil episodes import --format lerobot", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("dataset", type=Path, metavar="DATASET")
    p.add_argument("--format", required=True, choices=("lerobot",))
    p.add_argument("--root", type=Path, help="store directory (offline; the store stopped)")
    p.add_argument("--task", help="robosuite task of the episodes (needed unless autoil's)")
    p.add_argument(
        "--source",
        choices=SOURCES,
        default="human",
        help="source of episodes not exported by autoil (default human)",
    )
    p.add_argument("--cell", default="lerobot-import", help="cell id of foreign episodes")
    p.add_argument("--run-id", default="lerobot-import")
    p.add_argument("--keymap", type=Path, help=f"key map TOML (default {KEYMAP_NAME})")
    p.add_argument(
        "--no-sim",
        action="store_true",
        help="do not build the cell to check the features (no check)",
    )
    add_bus_flags(p)
    args = p.parse_args(argv)

    def run() -> dict[str, Any]:
        check_id(args.cell, "cell")
        check_id(args.run_id, "run_id")
        return import_lerobot(args)

    return run_import(args, run, (LeRobotFormatError, ValueError, KeyError))
