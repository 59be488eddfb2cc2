"""What one cell of a GPU grid costs, from what can be measured without a GPU.

No GPU has been lent to this project, so a GPU grid's wall time per cell cannot be measured
here. This script measures what does not need one and states the rest as an assumption:

1. **Work per training step and per action chunk**, counted (``torch.utils.flop_counter``:
   matmuls and convolutions, forward and backward) for the grid cell's own policy — the same
   ``[policy]`` / ``[train]`` tables ``autoil experiment`` would train — at its batch size, and
   for one chunk (B = 1) with its sampler and step count. Its CPU time here is measured too
   (one step and one chunk, after a warm-up), which gives this CPU's achieved rate.
2. **The simulator per step**, measured here: a ``RobosuiteCell`` of the cell's task with its
   cameras (rendered by llvmpipe on this CPU; a GPU node renders with its GPU, so this is an
   upper bound) and without (physics alone).
3. **What a cell runs**, from the grid file: policies trained (``recipe.rounds + 1``, each
   ``train.steps``), evaluation episodes (``recipe.eval_trials`` per policy), collection
   attempts (``N_A / p`` kept at pi_0's success rate ``p``, capped at
   ``recipe.max_autonomous_attempts``; ``--success`` gives ``p`` per ``recipe.n_human``, by
   default the study's Square rates), every episode counted at the full horizon (an upper
   bound: successes end early). Each cell is costed as it runs in the grid: the stages it
   forks from an earlier cell (a row's demonstrations, pi_0 and its evaluation) not counted.

The GPU itself enters only as ``--gpu-tflops``: the *achieved* dense bf16 rate for this network
(an assumption, printed with the result; by default 3 %, 10 % and 30 % of an H100 SXM's
989 TFLOP/s peak), and ``--chunk-s`` for one B = 1 chunk on the GPU (default 0.1 s: STACK.md's
DDIM-10 figure for the paper's image policy on a 2020 desktop GPU). Collection and evaluation
run on ``recipe.actors`` cells at once sharing the one GPU, their chunks served one after
another: an episode phase takes the longer of (episodes x one episode's time / actors) and
(all its chunks x ``--chunk-s``). Human demonstrations are not counted (people's time).

Run: ``.venv/bin/python bench/gpu_estimate.py [--grid configs/study/square_image_scales.toml]
[--cell 0] [--threads 2] [--gpu-tflops 30 99 297] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

os.environ.setdefault("MUJOCO_GL", "egl")

from inference import build_policy, fake_obs

from autoil.experiment.grid import load_grid, plan
from autoil.recipe.config import RecipeConfig
from bus import config as cfglib
from learner.train import load_experiment
from learner.variants import experiment_tables
from policies.diffusion import DiffusionConfig, DiffusionPolicy

STUDY_SQUARE = {10: 0.155, 50: 0.445}
"""The study's behaviour-cloning success on Square at low / med H (docs/study-protocol.md)."""
H100_BF16_DENSE_TFLOPS = 989.0


def build(data: dict) -> tuple[DiffusionPolicy, int]:
    """The cell's policy (untrained: its work, not its weights, is measured) and batch size."""
    exp = load_experiment(experiment_tables(data))
    if not isinstance(exp.policy, DiffusionConfig):
        raise SystemExit(
            f"bench/gpu_estimate.py: Diffusion Policy cells only (this one: {exp.policy})"
        )
    hw = tuple(data.get("actor", {}).get("image_hw", (84, 84)))
    return build_policy(exp.policy, hw), exp.train.batch_size


def measure_policy(policy: DiffusionPolicy, batch: int) -> dict[str, float]:
    cfg = policy.config
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    train_batch = {
        "obs": fake_obs(policy, batch, cfg.n_obs_steps),
        "action": torch.rand(batch, cfg.horizon, 7) * 2 - 1,
    }
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        loss = policy.compute_loss(train_batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    policy.train()
    with FlopCounterMode(display=False) as fc:
        step()
    train_flops = fc.get_total_flops()
    t0 = time.perf_counter()
    step()
    train_s = time.perf_counter() - t0
    policy.eval()
    obs = fake_obs(policy, 1, cfg.n_obs_steps)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        policy.predict_action(obs, gen)
    chunk_flops = fc.get_total_flops()
    with torch.no_grad():
        t0 = time.perf_counter()
        policy.predict_action(obs, gen)
        chunk_s = time.perf_counter() - t0
    return {
        "train_flops": train_flops,
        "train_cpu_s": train_s,
        "chunk_flops": chunk_flops,
        "chunk_cpu_s": chunk_s,
    }


def measure_sim(task: str, cameras: tuple[str, ...], hw: tuple[int, int], steps: int) -> float:
    """Seconds per env step (physics + cameras), zero actions from a seeded reset."""
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    cell = RobosuiteCell(SimCellConfig(task=task, cameras=cameras, camera_hw=hw, horizon=steps + 8))
    try:
        cell.reset(seed=0)
        zeros, ts = np.zeros((8, cell.action_dim)), np.zeros(8, dtype=np.int64)
        cell.exec_actions(zeros, ts)  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps // 8):
            cell.exec_actions(zeros, ts)
            cell.get_obs()
        return (time.perf_counter() - t0) / (steps // 8 * 8)
    finally:
        cell.close()


def hms(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min"


def span(low: float, high: float) -> str:
    """ "1.2 h", "1.1-1.2 h" or "50 min-1.2 h": a time's physics-only and llvmpipe-rendered
    bounds."""
    a, b = hms(low), hms(high)
    if a == b:
        return a
    same_unit = a.split()[1] == b.split()[1]
    return f"{a.split()[0]}-{b}" if same_unit else f"{a}-{b}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", type=Path, default=Path("configs/study/square_image_scales.toml"))
    p.add_argument("--cell", type=int, default=0, help="the cell whose policy is measured")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sim-steps", type=int, default=200)
    p.add_argument(
        "--gpu-tflops",
        type=float,
        nargs="+",
        default=[f * H100_BF16_DENSE_TFLOPS for f in (0.03, 0.1, 0.3)],
        help="achieved training TFLOP/s on the GPU (assumed; one estimate each)",
    )
    p.add_argument("--chunk-s", type=float, default=0.1, help="one B=1 chunk on the GPU (assumed)")
    p.add_argument(
        "--success",
        type=float,
        nargs="*",
        default=None,
        help="pi_0 success per n_human value, in the grid's order (default: the study's "
        "Square rates for N_H 10 / 50)",
    )
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    grid = load_grid(args.grid)
    if not 0 <= args.cell < len(grid.cells):
        p.error(f"--cell {args.cell}: the grid has cells 0..{len(grid.cells) - 1}")
    cell = grid.cells[args.cell]
    policy, batch = build(cell.data)
    n_params = sum(x.numel() for x in policy.parameters())
    print(
        f"gpu_estimate {args.grid} cell {cell.id} ({cell.label()}): {n_params:,} parameters, "
        f"batch {batch}; torch {torch.__version__}, {args.threads} threads, "
        f"{platform.processor() or platform.machine()}",
        flush=True,
    )
    m = measure_policy(policy, batch)
    cpu_tflops = m["train_flops"] / m["train_cpu_s"] / 1e12
    print(
        f"  training step: {m['train_flops'] / 1e12:.3f} TFLOP (matmul + conv, fwd + bwd); "
        f"CPU {m['train_cpu_s']:.2f} s ({cpu_tflops * 1e3:.0f} GFLOP/s achieved)"
    )
    print(
        f"  action chunk (B=1, {policy.config.sampler}-{policy.config.num_inference_steps}): "
        f"{m['chunk_flops'] / 1e9:.1f} GFLOP; CPU {m['chunk_cpu_s']:.2f} s",
        flush=True,
    )
    recipe = cfglib.load(RecipeConfig, cell.data, "recipe")
    actor = cell.data.get("actor", {})
    cams = tuple(actor.get("cameras", ()))
    hw = tuple(actor.get("image_hw", (84, 84)))
    sim_cam = measure_sim(recipe.task, cams, hw, args.sim_steps) if cams else None
    sim_phys = measure_sim(recipe.task, (), hw, args.sim_steps)
    print(
        f"  {recipe.task} step: physics {sim_phys * 1e3:.1f} ms"
        + (
            f", with {len(cams)} cameras {hw[0]}x{hw[1]} (llvmpipe) {sim_cam * 1e3:.1f} ms"
            if sim_cam
            else ""
        ),
        flush=True,
    )
    sim_s = sim_cam or sim_phys
    from actors.sim.robosuite_cell import reference_horizon

    horizon = recipe.eval_horizon or reference_horizon(recipe.task)
    n_h_values = sorted({c.data["recipe"]["n_human"] for c in grid.cells})
    rates = dict(zip(n_h_values, args.success)) if args.success else STUDY_SQUARE
    missing = [n for n in n_h_values if n not in rates]
    if missing:
        raise SystemExit(f"no success rate for n_human {missing[0]}: give --success per value")
    forks, _ = plan(grid.cells)
    steps = int(cell.data["train"]["steps"])
    chunks_per_ep = -(-horizon // policy.config.n_action_steps)
    k = max(1, recipe.actors)
    rows = []
    for c in grid.cells:
        r = cfglib.load(RecipeConfig, c.data, "recipe")
        attempts = min(r.attempts_per_round, int(np.ceil(r.n_autonomous_kept / rates[r.n_human])))
        fork = forks.get(c.index)
        stages = list(c.keys)
        shared = set(stages[: stages.index(fork.stage) + 1]) if fork else set()
        trainings = r.rounds + 1 - ("train-0" in shared)
        eval_eps = r.eval_trials * (r.rounds + 1 - ("eval-0" in shared))
        collect = attempts * r.rounds
        episodes = eval_eps + collect
        # one episode on one actor: the horizon's steps + its chunks, with llvmpipe's cameras
        # (upper bound) and with physics alone (a GPU node's rendering: lower bound)
        ep_s = {
            name: horizon * s + chunks_per_ep * args.chunk_s
            for name, s in (("llvmpipe", sim_s), ("physics", sim_phys))
        }
        gpu_bound = episodes * chunks_per_ep * args.chunk_s  # chunks served one at a time
        sim = {n: max(episodes * e / k, gpu_bound) for n, e in ep_s.items()}
        train = {t: trainings * steps * m["train_flops"] / (t * 1e12) for t in args.gpu_tflops}
        rows.append(
            {
                "cell": c.id,
                "label": c.label(),
                "attempts_per_round": attempts,
                "forks_after": fork.stage if fork else None,
                "trainings": trainings,
                "eval_episodes": eval_eps,
                "collect_episodes": collect,
                "episode_s": ep_s,
                "sim_s": sim,
                "train_s": train,
            }
        )
        print(
            f"  {c.id} ({c.label()}){' forks after ' + fork.stage if fork else ''}: "
            f"{trainings} x {steps:,} steps -> "
            + " / ".join(hms(v) for v in train.values())
            + f" at {' / '.join(f'{t:.0f}' for t in args.gpu_tflops)} TFLOP/s; "
            f"{eval_eps} eval + {collect} collection episodes on {k} actors "
            f"({ep_s['physics']:.0f}-{ep_s['llvmpipe']:.0f} s each) -> "
            f"{span(sim['physics'], sim['llvmpipe'])}; the cell: "
            + " / ".join(span(v + sim["physics"], v + sim["llvmpipe"]) for v in train.values()),
            flush=True,
        )
    for t in args.gpu_tflops:
        low, high = (
            sum(r["train_s"][t] + r["sim_s"][n] for r in rows) for n in ("physics", "llvmpipe")
        )
        print(
            f"  the grid's cells one after another on one GPU node, at {t:.0f} TFLOP/s: "
            f"{span(low, high)}"
        )
    out = {
        "grid": str(args.grid),
        "cell": cell.id,
        "parameters": n_params,
        "batch": batch,
        "threads": args.threads,
        "torch": torch.__version__,
        "horizon": horizon,
        "actors": k,
        "assumed_gpu_tflops": args.gpu_tflops,
        "assumed_chunk_s": args.chunk_s,
        "success_rates": rates,
        "sim_step_s": {"physics": sim_phys, "cameras": sim_cam},
        **m,
        "cells": rows,
    }
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
