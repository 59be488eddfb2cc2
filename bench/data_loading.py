"""Data loading vs training: batches/s of the mixture sampler + window gathering (numpy, to torch)
over training steps/s of the same config, same batch size, same machine (target >= 10: the
learner is never starved).

Episodes: scripted Lift demos written by ``autoil demo`` (made here in a temp dir unless --root
is given), half relabelled ``autonomous`` so the weighted 50-50 mixture is exercised.

Run: ``.venv/bin/python bench/data_loading.py [--root DIR] [--config configs/lift_smoke.toml]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from bus.config import read_toml
from learner.dataset import WindowDataset, load_episodes
from learner.train import build_policy, load_experiment, make_sampler, to_torch

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--root", type=Path)
    p.add_argument("--config", type=Path, default=REPO / "configs" / "lift_smoke.toml")
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args()
    exp = load_experiment(read_toml(args.config))
    torch.set_num_threads(max(1, exp.train.num_threads))
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root
        if root is None:
            from actors import demo

            root = Path(tmp)
            demo.main(["--env", "Lift", "--episodes", "10", "--out", str(root), "--seed", "0"])
        episodes = load_episodes(root, exp.data)
    episodes = [
        dataclasses.replace(e, meta=dataclasses.replace(e.meta, source="autonomous"))
        if i % 2
        else e
        for i, e in enumerate(episodes)
    ]
    pc = exp.policy
    dataset = WindowDataset(episodes, pc.input_keys, pc.horizon, pc.n_obs_steps, pc.n_action_steps)
    data_cfg = dataclasses.replace(
        exp.data, mixture="weighted", weights={"human": 0.5, "autonomous": 0.5}
    )
    sampler = make_sampler(dataset, data_cfg, seed=0)
    bs, dev = exp.train.batch_size, torch.device("cpu")
    t0 = time.perf_counter()
    for _ in range(args.batches):
        to_torch(dataset.batch(sampler.sample(bs)), dev)
    load_rate = args.batches / (time.perf_counter() - t0)
    policy, _ = build_policy(exp, dataset)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    batch = to_torch(dataset.batch(sampler.sample(bs)), dev)
    policy.compute_loss(batch).backward()  # warm-up
    t0 = time.perf_counter()
    for _ in range(args.steps):
        batch = to_torch(dataset.batch(sampler.sample(bs)), dev)
        loss = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    step_rate = args.steps / (time.perf_counter() - t0)
    print(
        f"{len(episodes)} episodes, {len(dataset)} windows, batch {bs}, config {args.config.name}"
    )
    print(
        f"mixture sampler + gather: {load_rate:.1f} batches/s; training: {step_rate:.2f} steps/s "
        f"(torch threads {torch.get_num_threads()}); "
        f"ratio {load_rate / step_rate:.0f}x (target >= 10)"
    )


if __name__ == "__main__":
    main()
