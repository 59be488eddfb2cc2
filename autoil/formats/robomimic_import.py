"""``autoil episodes import --format robomimic``: a robomimic HDF5 file -> autoil episodes.

    autoil episodes import --format robomimic demo.hdf5 --root DIR [--task T] [--source human]
    autoil episodes import --format robomimic demo.hdf5 --connect tcp/HOST:7447

Every ``data/demo_<i>`` becomes one episode: a new episode id, ``source`` (default ``human``),
seed None, round 0, policy_version ``none``, ``operator_s`` from the demo's attr (0 without),
``extra``: ``cell_config`` (so ``autoil episodes replay`` rebuilds the cell), ``robomimic_file``,
``robomimic_demo``, ``obs_from`` and ``origin_episode_id`` (files exported by autoil). The
initial state is ``states[0]`` + the demo's ``model_file`` (asset paths rewritten to this
robosuite install when they do not exist here). Per-step times are synthesised at the control
rate (``t_ns = i * 1e9 / control_hz``); robomimic rewards/dones are not kept as rewards.

Observations: the file's ``obs/`` as they are; a demo without ``obs`` (robosuite's raw
``demo.hdf5``) gets them from the simulator (``--obs-from``, see
:mod:`autoil.formats.robomimic_resim`).
``env_success``: re-checked in the simulator after the last action (default), or with
``--no-sim`` ``rewards[-1] > 0`` (unknown without rewards; demos without obs are then an error).

Targets: ``--root DIR`` writes each episode atomically to ``DIR/episodes/<task>/<id>.mcap`` and
adds it to ``DIR/index.sqlite`` (like ``reindex``, this offline form needs the store stopped);
``--connect ENDPOINT`` sends each episode to a running store (``send_episode``, must be
``committed``). The whole file is checked before anything is written (layout, shapes, finite
values, obs keys): a bad file writes nothing. Progress goes to stderr, one JSON line to stdout.
Exit status: 0 imported, 2 error (bad file or arguments: nothing written; a failure later, e.g.
the store refusing, leaves the episodes already reported as imported, each complete).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from actors.collect import cell_config_from_json, cell_config_json, new_episode_id
from actors.sim.initial_state import InitialState as SimInitialState
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.sim.wire import to_wire
from autoil.formats.import_sink import BusTarget, RootTarget, run_import
from autoil.formats.robomimic_io import (
    Demo,
    RobomimicFileError,
    cell_config_from_env_args,
    check_file,
    parse_json_attr,
    read_demo,
    sorted_demo_names,
)
from autoil.formats.robomimic_resim import OBS_FROM, localise_model_xml, resimulate
from bus.flags import add_bus_flags
from bus.keys import check_id
from bus.messages import SOURCES, EpisodeMeta, StepBlock
from episodes.format import Episode


def file_cell_config(data: h5py.Group, task: str | None) -> SimCellConfig:
    """The cell the demos came from: ``autoil_cell_config`` when autoil wrote the file, else
    robomimic's ``env_args`` (or robosuite's raw ``env`` + ``env_info``)."""
    attrs = data.attrs
    try:
        if "autoil_cell_config" in attrs:
            text = attrs["autoil_cell_config"]
            cfg = cell_config_from_json(text.decode() if isinstance(text, bytes) else text)
            return dataclasses.replace(cfg, task=task) if task else cfg
    except (TypeError, ValueError) as exc:
        raise RobomimicFileError(f"data attr autoil_cell_config: {exc}") from exc
    if "env_args" in attrs:
        meta = parse_json_attr(attrs["env_args"], "data attr env_args")
    elif "env_info" in attrs:
        meta = {
            "env_name": attrs.get("env"),
            "env_kwargs": parse_json_attr(attrs["env_info"], "data attr env_info"),
        }
        if isinstance(meta["env_name"], bytes):
            meta["env_name"] = meta["env_name"].decode()
    elif task:
        meta = {"env_name": task, "env_kwargs": {}}
    else:
        raise RobomimicFileError("data has neither env_args nor env/env_info (pass --task)")
    return cell_config_from_env_args(meta, task)


def _stored_config(cfg: SimCellConfig, obs: dict[str, np.ndarray]) -> SimCellConfig:
    """The config recorded in the episode: cameras as the observations have them."""
    images = {
        k[: -len("_image")]: v for k, v in obs.items() if k.endswith("_image") and v.ndim == 4
    }
    if not images:
        return dataclasses.replace(cfg, cameras=())
    shapes = {v.shape[1:3] for v in images.values()}
    hw = shapes.pop() if len(shapes) == 1 else cfg.camera_hw
    return dataclasses.replace(cfg, cameras=tuple(sorted(images)), camera_hw=tuple(hw))


def episode_of(
    demo: Demo,
    cfg: SimCellConfig,
    obs: dict[str, np.ndarray],
    init: Any,
    env_success: bool | None,
    ident: dict[str, Any],
) -> Episode:
    """The autoil episode of one demo (``ident``: cell, source, run_id, file, obs_from)."""
    n = demo.actions.shape[0]
    stored = _stored_config(cfg, obs)
    now = time.time_ns()
    extra = {
        "cell_config": cell_config_json(stored),
        "robomimic_file": ident["file"],
        "robomimic_demo": demo.name,
        "obs_from": ident["obs_from"],
    }
    if demo.origin_episode_id:
        extra["origin_episode_id"] = demo.origin_episode_id
    meta = EpisodeMeta(
        episode_id=new_episode_id(ident["cell"]),
        task=cfg.task,
        cell=ident["cell"],
        source=ident["source"],
        n_steps=n,
        policy_version="none",
        env_success=env_success,
        seed=None,
        round=0,
        run_id=ident["run_id"],
        control_hz=cfg.control_hz,
        operator_s=demo.operator_s,
        started_unix_ns=now,
        ended_unix_ns=now,
        extra=extra,
    )
    t_ns = np.round(np.arange(n) * (1e9 / cfg.control_hz)).astype(np.int64)
    steps = StepBlock(t_ns=t_ns, actions=demo.actions, obs=obs, states=demo.states)
    return Episode(meta=meta, steps=steps, initial_state=init)


class Importer:
    """Turns checked demos into episodes; owns the (lazily built) simulator cell."""

    def __init__(self, cfg: SimCellConfig, args: argparse.Namespace, horizon: int):
        self.cfg, self.args = cfg, args
        self.sim_cfg = dataclasses.replace(cfg, horizon=max(horizon, cfg.resolved_horizon))
        self.cell: RobosuiteCell | None = None
        self.modes: Counter[str] = Counter()
        self.worst_deviation = 0.0

    def ensure_cell(self, want_obs: bool) -> RobosuiteCell:
        """The simulator (cameras only when observations are to be rendered); built on first
        use (~1-2 s). RobomimicFileError when robosuite cannot build it."""
        cfg = self.sim_cfg if want_obs else dataclasses.replace(self.sim_cfg, cameras=())
        if self.cell is not None and self.cell.config != cfg:
            self.cell.close()
            self.cell = None
        if self.cell is None:
            try:
                self.cell = RobosuiteCell(cfg)
            except Exception as exc:  # robosuite raises bare Exceptions for unknown envs
                raise RobomimicFileError(
                    f"cannot build a {cfg.task!r} cell ({exc}); pass --task or --no-sim"
                ) from exc
        return self.cell

    def convert(self, demo: Demo) -> Episode:
        """One demo -> one episode (re-simulating unless ``--no-sim``). ValueError if it fails."""
        args = self.args
        init = SimInitialState(
            task=self.cfg.task,
            flat_state=demo.states[0],
            model_xml=demo.model_xml,
            seed=None,
            integration_state=demo.integration_state,
        )
        obs, success, mode = demo.obs, demo.reward_success, "file"
        if not args.no_sim:
            cell = self.ensure_cell(want_obs=obs is None)
            init = dataclasses.replace(init, model_xml=localise_model_xml(cell, init.model_xml))
            res = resimulate(
                cell,
                init,
                demo.states,
                demo.actions,
                want_obs=obs is None,
                obs_from=args.obs_from,
                tol=args.tol,
            )
            success = res.env_success
            self.worst_deviation = max(self.worst_deviation, res.deviation)
            if obs is None:
                obs, mode = res.obs, res.mode
        self.modes[mode] += 1
        ident = {
            "cell": args.cell,
            "source": args.source,
            "run_id": args.run_id,
            "file": Path(args.file).name,
            "obs_from": mode,
        }
        return episode_of(demo, self.cfg, obs or {}, to_wire(init), success, ident)

    def close(self) -> None:
        if self.cell is not None:
            self.cell.close()


def import_robomimic(args: argparse.Namespace) -> dict[str, Any]:
    """Check the whole file, then convert and store each demo; returns the summary."""
    try:
        f = h5py.File(args.file, "r")
    except OSError as exc:
        raise RobomimicFileError(f"{args.file}: not a readable HDF5 file ({exc})") from exc
    with f:
        if not isinstance(f.get("data"), h5py.Group):
            raise RobomimicFileError(f"{args.file}: no 'data' group (not a robomimic dataset)")
        data = f["data"]
        cfg = file_cell_config(data, args.task)
        check_id(cfg.task, "task")
        names = sorted_demo_names(list(data.keys()))
        lengths = check_file(data, names, need_obs=args.no_sim)
        todo = [n for n in names if lengths[n] > 0]
        importer = Importer(cfg, args, max(lengths.values(), default=1))
        if not args.no_sim and todo:  # fail on a cell robosuite cannot build before writing
            importer.ensure_cell(want_obs="obs" not in data[todo[0]])
        target = RootTarget(args.root) if args.root else BusTarget(args)
        ids: list[str] = []
        try:
            with target:
                for name in todo:
                    ep = importer.convert(read_demo(data, name))
                    target.put(ep)
                    ids.append(ep.meta.episode_id)
                    verdict = {True: "success", False: "failure", None: "unknown"}
                    print(
                        f"{name} -> {ep.meta.episode_id}: {ep.meta.n_steps} steps, obs from "
                        f"{ep.meta.extra['obs_from']}, {verdict[ep.meta.env_success]}",
                        file=sys.stderr,
                        flush=True,
                    )
        finally:
            importer.close()
    dev = importer.worst_deviation  # inf: some demo was never replayed (--obs-from states)
    return {
        "file": str(args.file),
        "task": cfg.task,
        "imported": len(ids),
        "skipped_empty": [n for n in names if lengths[n] == 0],
        "obs_from": dict(importer.modes),
        "max_state_deviation": None if math.isinf(dev) else dev,
        "target": target.describe(),
        "episode_ids": ids,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil episodes import", description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE.hdf5")
    p.add_argument("--format", required=True, choices=("robomimic",))
    p.add_argument("--root", type=Path, help="store directory (offline; the store stopped)")
    p.add_argument("--task", help="task of the episodes (default: the file's env_name)")
    p.add_argument("--source", choices=SOURCES, default="human")
    p.add_argument("--cell", default="robomimic-import", help="cell id recorded in the episodes")
    p.add_argument("--run-id", default="robomimic-import")
    p.add_argument(
        "--obs-from",
        choices=OBS_FROM,
        default="auto",
        help="how demos without obs get them (autoil.formats.robomimic_resim)",
    )
    p.add_argument("--tol", type=float, default=1e-6, help="replay deviation allowed by auto")
    p.add_argument(
        "--no-sim",
        action="store_true",
        help="no simulator: obs must be in the file, success from rewards",
    )
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def run() -> dict[str, Any]:
        check_id(args.cell, "cell")
        check_id(args.run_id, "run_id")
        return import_robomimic(args)

    return run_import(args, run, (RobomimicFileError, ValueError, KeyError, RuntimeError))
