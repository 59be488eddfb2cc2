"""A tiny low-dim Diffusion Policy with fitted normaliser, for tests (CPU, ~50k parameters)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from bus.messages import PolicySpec, TensorSpec
from policies.diffusion import DiffusionConfig, DiffusionPolicy

SPEC = PolicySpec(
    obs={"robot0_eef_pos": TensorSpec((3,), "float32"), "object": TensorSpec((10,), "float32")},
    action_dim=7,
)
CONFIG = DiffusionConfig(
    name="tiny",
    obs_keys=("robot0_eef_pos", "object"),
    down_dims=(16, 32),
    diffusion_step_embed_dim=16,
    num_inference_steps=10,
    sampler="ddim",
)


def tiny_policy(seed: int = 0, config: DiffusionConfig = CONFIG) -> DiffusionPolicy:
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config, SPEC)
    rng = np.random.default_rng(seed)
    policy.normalizer.fit(
        {
            "robot0_eef_pos": rng.normal(size=(50, 3)),
            "object": rng.normal(size=(50, 10)),
            "action": rng.uniform(-1, 1, size=(50, 7)),
        }
    )
    return policy


def obs_batch(b: int, to: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn((b, to, *v.shape), generator=g) for k, v in SPEC.obs.items()}


def tiny_run(run: Path) -> Path:
    """A real tiny training run's files: the learner's resumable state in ``RUN/state`` (after one
    real optimizer step) and an EMA checkpoint in ``RUN/checkpoints``; the checkpoint's path."""
    from learner.state import save_state
    from policies.checkpoint import save_checkpoint
    from policies.diffusion.ema import EMA

    policy = tiny_policy()
    ema = EMA(policy)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    sum(p.sum() for p in policy.parameters()).backward()
    optimizer.step()
    save_state(run, policy, ema.averaged, optimizer, {"step": 1, "ema_step": 1})
    meta = save_checkpoint(run / "checkpoints", ema.averaged, step=1, config={})
    return run / "checkpoints" / f"{meta.version}.safetensors"
