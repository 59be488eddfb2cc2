"""``autoil episodes export --format robomimic``: store episodes -> one robomimic HDF5 file.

    autoil episodes export --root DIR --format robomimic --out lift.hdf5 \\
        [--task Lift] [--source human] [--label success] [--round 3] [--compress]

Works offline on a store root (its ``index.sqlite``) or any folder of episode files, never the bus
(a running store may keep writing; the export sees the episodes indexed when it started). The
layout is described in :mod:`autoil.formats.robomimic_io`; demos are numbered in commit order.

Every exported episode must be simulated (recorded ``states``, an initial state with its model
XML and ``extra["cell_config"]``) and all of them must come from the same kind of cell (task,
robot, controller, rate, cameras; seeds and horizons may differ), since a robomimic file has one
``env_args``; otherwise the command fails naming the episode, and narrows with ``--task`` etc.
0-step episodes are skipped (robomimic cannot sample them). The file is written as
``OUT.partial`` and renamed when complete: an error or a crash never leaves a half-written OUT.
Exit status: 0 written, 2 nothing written (bad arguments, no index, no match, bad episode).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from actors.collect import cell_config_from_json, cell_config_json
from actors.sim.robosuite_cell import SimCellConfig
from actors.sim.wire import INTEGRATION
from autoil.formats.robomimic_io import FORMAT, RobomimicFileError, demo_name, env_args, same_cell
from bus.errors import MessageError
from bus.messages import SOURCES, EpisodeQuery
from episodes.format import Episode, read_episode
from replay_store.offline import (
    Unreadable,
    add_skip_flag,
    open_index,
    query_all,
    unreadable_mode,
)


@dataclass
class ExportReport:
    """What an export wrote."""

    demos: int = 0
    samples: int = 0
    skipped: list[str] = field(default_factory=list)
    masks: dict[str, list[str]] = field(default_factory=dict)


def select_rows(
    root: Path, query: EpisodeQuery, unreadable: Unreadable = "error"
) -> list[dict[str, Any]]:
    """Index rows matching ``query`` (all pages), oldest commit first; ``root`` is a store root or
    a folder of episode files (:mod:`replay_store.offline`). NotEpisodesError if it is neither, a
    store root has no index, or a folder holds unreadable files (unless ``unreadable="skip"``:
    then they are listed on stderr)."""
    with open_index(Path(root), unreadable) as off:
        return query_all(off.index, query)


def common_cell_config(rows: list[dict[str, Any]]) -> SimCellConfig:
    """The one cell config of all rows (horizon: the largest); RobomimicFileError otherwise."""
    configs = []
    for row in rows:
        text = row["extra"].get("cell_config")
        if text is None:
            raise RobomimicFileError(f"{row['episode_id']}: no cell_config (not simulated)")
        try:
            configs.append(cell_config_from_json(text))
        except (TypeError, ValueError) as exc:
            raise RobomimicFileError(f"{row['episode_id']}: bad cell_config: {exc}") from exc
    first = configs[0]
    for row, cfg in zip(rows, configs):
        if not same_cell(cfg, first):
            raise RobomimicFileError(
                f"{row['episode_id']} was recorded in another kind of cell than "
                f"{rows[0]['episode_id']} ({cell_config_json(cfg)} vs {cell_config_json(first)}); "
                "narrow the export with --task/--source/--round"
            )
    return replace(first, horizon=max(c.resolved_horizon for c in configs))


def sparse_rewards(n: int, env_success: bool | None) -> tuple[np.ndarray, np.ndarray]:
    """(rewards (n,) float64, dones (n,) int64): 1.0 / 1 at the last step (reward iff success)."""
    rewards, dones = np.zeros(n, dtype=np.float64), np.zeros(n, dtype=np.int64)
    if n:
        rewards[-1] = 1.0 if env_success else 0.0
        dones[-1] = 1
    return rewards, dones


def write_demo(group: h5py.Group, ep: Episode, compress: bool) -> None:
    """One episode as ``data/demo_<i>`` (RobomimicFileError if it has no states/initial state)."""
    meta, steps, init = ep.meta, ep.steps, ep.initial_state
    if steps.states is None or init is None:
        raise RobomimicFileError(f"{meta.episode_id}: no recorded states or no initial state")
    gzip = {"compression": "gzip", "compression_opts": 4} if compress else {}
    for key, arr in sorted(steps.obs.items()):
        group.create_dataset(f"obs/{key}", data=np.asarray(arr), **gzip)
    group.create_dataset("actions", data=np.asarray(steps.actions))
    group.create_dataset("states", data=np.asarray(steps.states, dtype=np.float64))
    rewards, dones = sparse_rewards(meta.n_steps, meta.env_success)
    group.create_dataset("rewards", data=rewards)
    group.create_dataset("dones", data=dones)
    attrs = group.attrs
    attrs["num_samples"] = meta.n_steps
    attrs["model_file"] = init.model_xml
    attrs["autoil_episode_id"] = meta.episode_id
    attrs["source"] = meta.source
    attrs["round"] = meta.round
    attrs["policy_version"] = meta.policy_version
    attrs["operator_s"] = meta.operator_s
    if meta.seed is not None:
        attrs["seed"] = meta.seed
    if meta.env_success is not None:
        attrs["env_success"] = int(meta.env_success)
    if INTEGRATION in init.extra:
        attrs["autoil_integration_state"] = np.asarray(init.extra[INTEGRATION], dtype=np.float64)


def _write_file(
    f: h5py.File, root: Path, rows: list[dict[str, Any]], cfg: SimCellConfig, compress: bool
) -> ExportReport:
    report = ExportReport(masks={s: [] for s in SOURCES})
    data = f.create_group("data")
    for row in rows:
        if row["n_steps"] == 0:
            report.skipped.append(row["episode_id"])
            continue
        ep = read_episode(root / row["path"])
        name = demo_name(report.demos)
        write_demo(data.create_group(name), ep, compress)
        report.masks[ep.meta.source].append(name)
        report.demos += 1
        report.samples += ep.meta.n_steps
        print(f"{name}: {ep.meta.episode_id} ({ep.meta.n_steps} steps)", file=sys.stderr)
    data.attrs["total"] = report.samples
    data.attrs["env_args"] = json.dumps(env_args(cfg))
    data.attrs["autoil_format"] = FORMAT
    data.attrs["autoil_cell_config"] = cell_config_json(cfg)
    for source, names in report.masks.items():
        if names or source in ("human", "autonomous"):
            f.create_dataset(f"mask/{source}", data=np.array(names, dtype="S"))
    return report


def export_robomimic(
    root: Path,
    out: Path,
    query: EpisodeQuery,
    *,
    compress: bool = False,
    unreadable: Unreadable = "error",
) -> ExportReport:
    """Write the episodes of ``root`` matching ``query`` to ``out`` (atomically, see module doc).

    Raises RobomimicFileError (nothing matches, mixed cells, not simulated), EpisodeFileError
    (an unreadable episode file) or OSError; ``out`` is then untouched.
    """
    root, out = Path(root), Path(out)
    rows = select_rows(root, query, unreadable)
    if not rows:
        raise RobomimicFileError(f"no episode in {root} matches the filters")
    cfg = common_cell_config(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    try:
        with h5py.File(partial, "w") as f:
            report = _write_file(f, root, rows, cfg, compress)
        if report.demos == 0:
            raise RobomimicFileError("every matching episode has 0 steps")
        with open(partial, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(partial, out)
        fd = os.open(out.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    finally:
        partial.unlink(missing_ok=True)
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil episodes export", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root", required=True, type=Path, help="store root, or any folder of episode files"
    )
    p.add_argument("--format", required=True, choices=("robomimic",))
    p.add_argument("--out", required=True, type=Path, metavar="FILE.hdf5")
    p.add_argument("--task")
    p.add_argument("--source", choices=SOURCES)
    p.add_argument(
        "--label", choices=("success", "failure", "error", "untagged"), help="newest tag label"
    )
    p.add_argument("--round", type=int)
    p.add_argument("--compress", action="store_true", help="gzip the observation datasets")
    add_skip_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        query = EpisodeQuery(task=args.task, source=args.source, label=args.label, round=args.round)
        report = export_robomimic(
            args.root,
            args.out,
            query,
            compress=args.compress,
            unreadable=unreadable_mode(args),
        )
    except (RobomimicFileError, MessageError, OSError) as exc:  # NotEpisodesError is an OSError
        print(f"autoil episodes export: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                "out": str(args.out),
                "format": "robomimic",
                "demos": report.demos,
                "samples": report.samples,
                "skipped": report.skipped,
                "masks": {k: len(v) for k, v in report.masks.items()},
            }
        )
    )
    return 0
