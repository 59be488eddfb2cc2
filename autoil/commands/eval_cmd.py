"""``autoil eval``: success rate of a checkpoint in simulation, with a 95% Wilson interval.

    autoil eval --checkpoint run/checkpoints/V.safetensors --env Lift --trials 50 [--actors 2]

Trial i starts from the initial state drawn with seed S+i (the same starts for every
checkpoint) and its sampling noise is reseeded with S+i too, so two evaluations of one
checkpoint on the same seeds give the same result. Each trial is one
``actors.runner.run_episode`` with the checkpoint's To/Ta, up to the horizon (default: the
reference protocol's, ``actors.sim.robosuite_cell.REFERENCE_HORIZONS``: 400 steps for Lift, Can,
Square); success by ``--success-rule``: ``any`` (default: success at any step within the
horizon, the reference's and robomimic's rule) or ``final`` (success at the last step, stopping
after 3 consecutive successes: this project's original rule). Nothing is recorded: the recorder's
chunks go to a null sink. ``--actors K`` runs K spawned worker processes, one cell each. Prints a
summary line, or with ``--json`` one JSON object {"trials", "successes", "success_rate",
"ci95": [lo, hi], "success_rule", "horizon", "per_trial": [{seed, success, n_steps,
success_step, stages}], "stages": {stage: trials that reached it}, ...}: the task's stages
(``actors.sim.stages``, e.g. Lift's grasped and lifted) beside success. ``--set KEY=VALUE``
changes an inference-time field of the checkpoint's policy (IDQL's ``num_samples``,
``selection``, ``temperature``: ``--set num_samples=1`` evaluates its actor alone); any other key
is an error, and the summary records the overrides. ``--object-xy-scale S`` evaluates out of
distribution: every trial's objects start S times as far from their placement centres as the
seed's own draw (the reset service's ``object_xy_scale`` variant, which collects from the same
rho'_0), recorded as ``initial_states`` — the study's ID / OOD table, one command per column.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any

from actors.sim.stages import stage_counts, stages_of
from autoil.results.stats import wilson_interval
from bus.messages import EpisodeChunk


class NullSink:
    """A ChunkSink that keeps nothing (evaluation rollouts are not stored)."""

    def put(self, chunk: EpisodeChunk) -> None:
        pass


def trial_reset(cell: Any, seed: int, object_xy_scale: float = 1.0) -> None:
    """Start trial ``seed``: the env's own initial-state draw from ``seed`` (rho_0), with each
    object moved into the ring beyond its placement box up to ``object_xy_scale`` times it when
    that is not 1 (rho'_0, the reset service's ``object_xy_scale`` variant: out-of-distribution
    positions, none inside rho_0's box)."""
    cell.reset(seed=seed)
    if object_xy_scale != 1.0:
        from actors.sim.starts import scale_objects

        scale_objects(cell, object_xy_scale)


def rollouts(
    checkpoint: str,
    task: str,
    seeds: list[int],
    horizon: int,
    success_rule: str,
    sampler: str | None,
    steps: int | None,
    threads: int,
    overrides: dict[str, str] | None = None,
    object_xy_scale: float = 1.0,
) -> list[dict]:
    """Run one trial per seed in this process (initial state and sampling noise both seeded
    with it); [{seed, success, n_steps, success_step, wall_s}]. ``overrides``: inference-time
    config fields of the checkpoint's policy (:func:`policies.algorithms.set_inference`);
    ``object_xy_scale``: see :func:`trial_reset`."""
    import torch

    from actors.recorder import ChunkPipe, EpisodeRecorder
    from actors.runner import EpisodeLimits, run_episode
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
    from policies.algorithms import set_inference
    from policies.runtime import DiffusionRuntime

    torch.set_num_threads(threads)
    runtime = DiffusionRuntime.from_path(
        Path(checkpoint), sampler=sampler, num_inference_steps=steps
    )
    set_inference(runtime.policy, overrides or {})
    cams = runtime.policy.config.cameras
    hw = runtime.spec.obs[f"{cams[0]}_image"].shape[:2] if cams else (84, 84)
    cell = RobosuiteCell(
        SimCellConfig(
            task=task,
            cameras=cams,
            camera_hw=hw,
            seed=seeds[0],
            horizon=horizon,
            action_space=runtime.spec.action_space,
        )
    )
    pipe = ChunkPipe(NullSink())
    try:
        runtime.check_cell(cell.obs_spec, cell.action_dim, cell.action_space)
        recorder = EpisodeRecorder(pipe)
        limits = EpisodeLimits(
            max_steps=horizon,
            n_action_steps=runtime.spec.n_action_steps,
            n_obs_steps=runtime.spec.n_obs_steps,
            success_rule=success_rule,
        )  # type: ignore[arg-type]
        out = []
        for seed in seeds:
            trial_reset(cell, seed, object_xy_scale)
            runtime.reseed(seed)
            recorder.begin(f"eval-{seed}")
            result = run_episode(cell, runtime, recorder, limits, record_state=False)
            recorder.abandon()
            out.append(
                {
                    "seed": seed,
                    "success": bool(result.env_success),
                    "n_steps": result.n_steps,
                    "success_step": result.success_step,
                    "stages": result.stages,
                    "wall_s": round(result.wall_s, 3),
                }
            )
            # progress on stderr (stdout carries the summary, --json included)
            print(
                f"trial seed {seed}: {'success' if result.env_success else 'failure'} in "
                f"{result.n_steps} steps ({len(out)}/{len(seeds)} of this worker, "
                f"{sum(r['success'] for r in out)} successes)",
                file=sys.stderr,
                flush=True,
            )
        return out
    finally:
        pipe.close()
        cell.close()


def _worker(job: tuple) -> list[dict]:
    return rollouts(*job)


def evaluate(
    checkpoint: str,
    task: str,
    trials: int,
    seed: int = 0,
    actors: int = 1,
    max_steps: int | None = None,
    sampler: str | None = None,
    steps: int | None = None,
    success_rule: str = "any",
    overrides: dict[str, str] | None = None,
    object_xy_scale: float = 1.0,
) -> dict:
    """Roll out ``trials`` seeded trials over ``actors`` processes; the summary dict.
    ``max_steps`` None: the task's reference horizon (ValueError for a task without one).
    ``overrides``: {field: text} inference-time fields of the policy's config (``--set``).
    ``object_xy_scale``: the initial distribution (1: rho_0; else :func:`trial_reset`)."""
    from actors.runner import SUCCESS_RULES
    from actors.sim.robosuite_cell import reference_horizon

    if success_rule not in SUCCESS_RULES:
        raise ValueError(f"success rule must be one of {SUCCESS_RULES}, got {success_rule!r}")
    if not (math.isfinite(object_xy_scale) and (object_xy_scale > 1 or object_xy_scale == 1)):
        raise ValueError(
            "--object-xy-scale must be 1 (rho_0) or a number > 1 (starts in the ring between "
            f"rho_0's placement box and that box scaled), got {object_xy_scale}"
        )
    horizon = int(max_steps) if max_steps else reference_horizon(task)
    seeds = [seed + i for i in range(trials)]
    t0 = time.monotonic()
    if actors <= 1:
        results = rollouts(
            checkpoint,
            task,
            seeds,
            horizon,
            success_rule,
            sampler,
            steps,
            1,
            overrides,
            object_xy_scale,
        )
    else:
        os.environ.setdefault("LP_NUM_THREADS", "1")
        jobs = [
            (
                checkpoint,
                task,
                seeds[k::actors],
                horizon,
                success_rule,
                sampler,
                steps,
                1,
                overrides,
                object_xy_scale,
            )
            for k in range(actors)
            if seeds[k::actors]
        ]
        with multiprocessing.get_context("spawn").Pool(len(jobs)) as pool:
            results = [r for part in pool.map(_worker, jobs) for r in part]
    results.sort(key=lambda r: r["seed"])
    k = sum(r["success"] for r in results)
    lo, hi = wilson_interval(k, len(results))
    return {
        "trials": len(results),
        "successes": k,
        "success_rate": k / max(1, len(results)),
        "ci95": [round(lo, 4), round(hi, 4)],
        "task": task,
        "checkpoint": checkpoint,
        "seed": seed,
        "mean_steps": sum(r["n_steps"] for r in results) / max(1, len(results)),
        "success_rule": success_rule,
        "horizon": horizon,
        "noise_seeds": "trial seed",
        "overrides": dict(overrides or {}),
        "initial_states": (
            "rho_0" if object_xy_scale == 1.0 else f"object_xy_scale={object_xy_scale:g}"
        ),
        "per_trial": [
            {k: r[k] for k in ("seed", "success", "n_steps", "success_step", "stages")}
            for r in results
        ],
        "stages": stage_counts([r["stages"] for r in results], stages_of(task)),
        "wall_s": round(time.monotonic() - t0, 2),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil eval", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint",
        required=True,
        help="a policy checkpoint, RUN/checkpoints/V.safetensors (with V.json beside "
        "it); not RUN/state/last.safetensors, the resumable training state",
    )
    p.add_argument("--env", required=True, help="robosuite task, e.g. Lift")
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--actors", type=int, default=1, help="worker processes (spawned)")
    p.add_argument("--seed", type=int, default=100_000, help="trial i uses seed SEED+i")
    p.add_argument(
        "--max-steps",
        type=int,
        help="horizon (default: the task's reference horizon, e.g. 400 for Lift)",
    )
    p.add_argument(
        "--success-rule",
        choices=("any", "final"),
        default="any",
        help="any: success at any step within the horizon (robomimic's; default); "
        "final: success at the last step, stopping after 3 in a row",
    )
    p.add_argument("--sampler", choices=("ddpm", "ddim"), help="override the checkpoint's sampler")
    p.add_argument("--inference-steps", type=int, help="override the number of reverse steps")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="change an inference-time field of the checkpoint's policy (repeatable); "
        "IDQL: num_samples (1 = its actor alone), selection, temperature",
    )
    p.add_argument(
        "--object-xy-scale",
        type=float,
        default=1.0,
        metavar="S",
        help="out-of-distribution initial states: each object's offset from its "
        "placement centre times S (the reset service's object_xy_scale variant; "
        "default 1: the task's own distribution)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def parse_overrides(items: list[str]) -> dict[str, str]:
    """["k=v", ...] -> {k: v}; ValueError for an item without '=' or a key given twice."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        if key.strip() in out:
            raise ValueError(f"--set {key.strip()!r} given twice")
        out[key.strip()] = value.strip()
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.trials < 1 or args.actors < 1:
        print("autoil eval: --trials and --actors must be >= 1", file=sys.stderr)
        return 2
    from policies.checkpoint import CheckpointError

    try:
        summary = evaluate(
            args.checkpoint,
            args.env,
            args.trials,
            args.seed,
            args.actors,
            args.max_steps,
            args.sampler,
            args.inference_steps,
            args.success_rule,
            parse_overrides(args.overrides),
            args.object_xy_scale,
        )
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"autoil eval: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi = summary["ci95"]
        print(
            f"{args.env}: {summary['successes']}/{summary['trials']} successes, "
            f"rate {summary['success_rate']:.3f} (95% CI {lo:.3f}-{hi:.3f}), "
            f"rule {summary['success_rule']}, horizon {summary['horizon']}, "
            f"initial states {summary['initial_states']}, "
            f"{summary['wall_s']} s"
        )
        if summary["stages"]:
            print(
                "stages reached: "
                + ", ".join(f"{n} {k}/{summary['trials']}" for n, k in summary["stages"].items())
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
