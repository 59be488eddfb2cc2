"""``autoil demo``: collect human demonstrations (scripted demonstrator, or a person at a device).

    autoil demo --env Lift --episodes 20 --out DIR           # MCAP files in DIR
    autoil demo --env Lift --episodes 10 --connect tcp/H:P   # streamed to the store

Scripted demonstrators stand in for skilled but imperfect human teleoperators (``--quality``);
``--device keyboard|spacemouse`` puts a person in the loop instead. Episode ``i`` starts from the
initial state drawn with seed ``S + i`` and its operator style is drawn from the same seed, so a
run is reproducible. Every episode is ``source=human`` and records its operator time.

With ``--connect``/``--listen`` the episodes go through a disk spool to the store. Without
``--cell`` and ``--spool``, each worker takes the first free slot of this host: cell id
``demo-<host>-<k>`` (k = 0, 1, ...) and its spool ``<state dir>/autoil/spool/demo-<host>-<k>``
("free": no running worker holds that spool's lock), so N workers started the same way on one
machine do not collide, and a restarted worker takes a slot back and first delivers what its spool
still holds. An explicit ``--cell`` (or ``--spool``) that another worker holds is an error naming
the fix. With ``--out`` (no spool) the default cell id is ``demo-<host>``. The command
ends when the store has acknowledged every one (or after ``--deliver-timeout`` seconds, leaving
the rest in the spool for the next run). A full spool (the store unreachable for long) stops
collection with exit code 4 and a message; nothing spooled is lost. A one-line JSON summary goes
to stdout at the end; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
from pathlib import Path

from actors.collect import Collector, CollectorIdentity, EpisodeSummary
from actors.demonstrators import DemoConfig
from actors.policies import ScriptedPolicy
from actors.recorder import ChunkPipe, EpisodeRecorder
from actors.runner import EpisodeLimits
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig, check_task
from actors.sinks import (
    EXITS,
    DirectorySink,
    StoreDelivery,
    claim_slot,
    default_spool_dir,
)
from actors.spool import Spool
from bus.config import config_hash
from bus.errors import ConfigError
from bus.flags import add_bus_flags, resolve
from bus.keys import check_id
from bus.messages.policy import ACTION_SPACES
from bus.runner import run_command


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="autoil demo",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", required=True, help="robosuite task, e.g. Lift, NutAssemblySquare")
    p.add_argument("--episodes", type=int, default=10, help="number of demonstrations")
    p.add_argument("--out", type=Path, help="write MCAP files here (no bus)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i")
    p.add_argument(
        "--quality",
        type=float,
        default=DemoConfig.quality,
        help="scripted operator skill: 1 crisp expert, lower = slower, sloppier",
    )
    p.add_argument("--device", choices=("scripted", "keyboard", "spacemouse"), default="scripted")
    p.add_argument(
        "--cameras",
        nargs="*",
        default=[],
        metavar="CAM",
        help="cameras to record, e.g. agentview robot0_eye_in_hand",
    )
    p.add_argument("--image-size", type=int, nargs=2, default=(84, 84), metavar=("H", "W"))
    p.add_argument("--no-cheap-render", action="store_true", help="robosuite's default rendering")
    p.add_argument("--max-steps", type=int, help="horizon (default: the task's)")
    p.add_argument(
        "--action-space",
        choices=ACTION_SPACES,
        default="delta",
        help="delta actions, or absolute pose targets (OSC_POSE with absolute input; "
        "actors.sim.action_space)",
    )
    p.add_argument(
        "--cell",
        help="cell id recorded in the episodes (default: with the store, "
        "the first free slot demo-<host>-<k>; with --out, demo-<host>)",
    )
    p.add_argument("--round", type=int, default=0)
    p.add_argument("--run-id", default="adhoc")
    p.add_argument("--chunk-steps", type=int, default=50, help="steps per episode chunk")
    p.add_argument(
        "--spool", type=Path, help="spool directory (default: the cell's, in the state dir)"
    )
    p.add_argument("--spool-max-bytes", type=int, default=2 * 2**30)
    p.add_argument(
        "--deliver-timeout",
        type=float,
        default=600.0,
        help="seconds to wait for the store to acknowledge the last episodes",
    )
    add_bus_flags(p)
    return p


def _progress(i: int, n: int, s: EpisodeSummary) -> None:
    verdict = {True: "success", False: "failure", None: "no ground truth"}[s.env_success]
    print(
        f"episode {i + 1}/{n} {s.episode_id}: {verdict}, {s.n_steps} steps, "
        f"operator {s.operator_s:.1f} s, wall {s.wall_s:.1f} s",
        file=sys.stderr,
        flush=True,
    )


def make_policy(args: argparse.Namespace, cell: RobosuiteCell) -> object:
    if args.device == "scripted":
        return ScriptedPolicy(
            args.env,
            DemoConfig(quality=args.quality, seed=args.seed, control_hz=cell.control_hz),
            cell.privileged,
            cell.from_delta,
        )
    from actors.teleop import TeleopPolicy, open_device

    return TeleopPolicy(open_device(args.device, cell.env), cell.env)


def collect(
    args: argparse.Namespace, pipe: ChunkPipe, cfg_hash: str, stop: threading.Event | None = None
) -> list[EpisodeSummary]:
    """``args.episodes`` demonstrations into ``pipe`` (fewer when ``stop`` is set: between
    episodes, so every one started is finished and kept)."""
    cell_cfg = SimCellConfig(
        task=args.env,
        cameras=tuple(args.cameras),
        camera_hw=tuple(args.image_size),
        cheap_render=not args.no_cheap_render,
        seed=args.seed,
        horizon=args.max_steps,
        action_space=args.action_space,
    )
    cell = RobosuiteCell(cell_cfg)
    try:
        policy = make_policy(args, cell)
        recorder = EpisodeRecorder(pipe, chunk_steps=args.chunk_steps)
        identity = CollectorIdentity(
            cell=args.cell,
            source="human",
            run_id=args.run_id,
            round=args.round,
            config_hash=cfg_hash,
        )
        limits = EpisodeLimits(max_steps=cell.horizon, n_action_steps=1, n_obs_steps=1)
        collector = Collector(cell, policy, recorder, identity, limits)
        out = []
        for i in range(args.episodes):
            if stop is not None and stop.is_set():
                break
            summary = collector.run_one(seed=args.seed + i)
            _progress(i, args.episodes, summary)
            out.append(summary)
        pipe.flush()
        return out
    finally:
        cell.close()


def host_cell() -> str:
    """``demo-<host>``: this machine's cell id prefix (``_`` is not allowed in ids)."""
    return check_id(f"demo-{socket.gethostname()}".replace("_", "-"), "cell")


def _cell_and_spool(args: argparse.Namespace) -> tuple[str, Spool | Path]:
    """The cell id and spool of a worker streaming to the store: the first free slot of this
    host when neither ``--cell`` nor ``--spool`` is given (see the module docstring)."""
    if args.cell is None and args.spool is None:
        return claim_slot(host_cell(), args.spool_max_bytes)
    cell = args.cell or host_cell()
    return cell, args.spool or default_spool_dir(cell)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    to_bus = bool(args.connect or args.listen)
    if bool(args.out) == to_bus:
        print(
            "autoil demo: give either --out DIR (files) or --connect/--listen (the store)",
            file=sys.stderr,
        )
        return 2
    return run_command(
        "demo", args.verbose - 1, lambda stop: _demo(args, stop, to_bus), exits=EXITS
    )


def _demo(args: argparse.Namespace, stop: threading.Event, to_bus: bool) -> int:
    """Collect (stopping between episodes on SIGINT/SIGTERM), then print the JSON summary."""
    if args.cell is not None:
        check_id(args.cell, "cell")
    if args.episodes < 0:  # 0: only deliver what an earlier run left in the spool
        raise ConfigError(f"--episodes must be >= 0, got {args.episodes}")
    check_task(args.env)  # before the output folder or the spool is made
    resolved = resolve(args)
    cfg_hash = config_hash(vars(args) | {"out": str(args.out), "spool": str(args.spool)})
    t0 = time.monotonic()
    if to_bus:
        args.cell, spool = _cell_and_spool(args)
        with StoreDelivery(resolved.bus, args.cell, spool, args.spool_max_bytes) as store:
            spool_dir = store.spool.root
            summaries = collect(args, store.pipe, cfg_hash, stop)
            delivered = store.wait_delivered(args.deliver_timeout)
        target = {
            "store": list(resolved.bus.endpoints()[0] or resolved.bus.endpoints()[1]),
            "cell": args.cell,
            "spool": str(spool_dir),
            "delivered": delivered,
        }
    else:
        args.cell = args.cell or host_cell()
        pipe = ChunkPipe(DirectorySink(args.out))
        try:
            summaries = collect(args, pipe, cfg_hash, stop)
        finally:
            pipe.close()
        delivered, target = True, {"out": str(args.out)}
    successes = sum(1 for s in summaries if s.env_success)
    print(
        json.dumps(
            {
                "task": args.env,
                "episodes": len(summaries),
                "successes": successes,
                "success_rate": successes / max(1, len(summaries)),
                "mean_steps": sum(s.n_steps for s in summaries) / max(1, len(summaries)),
                "operator_s": round(sum(s.operator_s for s in summaries), 2),
                "wall_s": round(time.monotonic() - t0, 2),
                **target,
                "episode_ids": [s.episode_id for s in summaries],
            }
        )
    )
    return 0 if delivered else 3


if __name__ == "__main__":
    sys.exit(main())
