"""Latency of one action chunk (B=1, To=2 -> Ta=8) with DDIM-10 and DDPM-100, p50 / p99.

Times ``DiffusionPolicy.predict_action`` (normalise, encode, the reverse process, unnormalise)
for the config's policy with random weights and a fitted normaliser on a 19-D low-dim
observation (or the config's cameras at 84x84). Compared against: nothing but itself — the
reference reports ~0.1 s per DDIM-10 chunk on a 2020 desktop GPU.

Run: ``.venv/bin/python bench/inference.py [--config configs/lift.toml] [--device cpu|cuda]
[--repeat 20]``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np
import torch

from bus.config import read_toml
from bus.messages import PolicySpec, TensorSpec
from learner.train import load_experiment
from policies.diffusion import DiffusionPolicy

LOWDIM = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def make_policy(config_path: str, device: torch.device) -> DiffusionPolicy:
    cfg = load_experiment(read_toml(config_path)).policy
    obs = {k: TensorSpec((LOWDIM.get(k, 3),), "float32") for k in cfg.obs_keys}
    obs |= {k: TensorSpec((84, 84, 3), "uint8") for k in cfg.image_keys}
    policy = DiffusionPolicy(cfg, PolicySpec(obs=obs, action_dim=7, n_obs_steps=cfg.n_obs_steps,
                                             horizon=cfg.horizon, n_action_steps=cfg.n_action_steps))  # fmt: skip
    rng = np.random.default_rng(0)
    policy.normalizer.fit({k: rng.normal(size=(100, *obs[k].shape)) for k in cfg.obs_keys}
                          | {"action": rng.uniform(-1, 1, (100, 7))})  # fmt: skip
    return policy.to(device).eval()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/lift.toml")
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    policy = make_policy(args.config, dev)
    gen = torch.Generator().manual_seed(0)
    obs = {k: (torch.randint(0, 256, (1, 2, *s.shape), dtype=torch.uint8) if s.dtype == "uint8"
               else torch.randn(1, 2, *s.shape)).to(dev) for k, s in policy.spec.obs.items()}  # fmt: skip
    print(f"inference, {args.config}: down_dims {list(policy.config.down_dims)}, "
          f"{sum(x.numel() for x in policy.model.parameters()):,} U-Net parameters, B=1, "
          f"{args.device}, {args.threads} threads, torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}")  # fmt: skip
    for sampler, steps, repeat in (
        ("ddim", 10, args.repeat),
        ("ddpm", 100, max(3, args.repeat // 4)),
    ):
        times = []
        for i in range(repeat + 1):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            policy.predict_action(obs, gen, sampler, steps)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i:
                times.append(time.perf_counter() - t0)
        p50, p99 = np.percentile(times, 50) * 1e3, np.percentile(times, 99) * 1e3
        print(
            f"  {sampler.upper()}-{steps:<3} p50 {p50:8.1f} ms  p99 {p99:8.1f} ms  ({repeat} chunks)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
