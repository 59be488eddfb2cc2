"""A tiny low-dim Diffusion Policy with fitted normaliser, for tests (CPU, ~50k parameters)."""

from __future__ import annotations

import numpy as np
import torch

from bus.messages import PolicySpec, TensorSpec
from policies.diffusion import DiffusionConfig, DiffusionPolicy

SPEC = PolicySpec(
    obs={"robot0_eef_pos": TensorSpec((3,), "float32"), "object": TensorSpec((10,), "float32")},
    action_dim=7,
)
CONFIG = DiffusionConfig(name="tiny", obs_keys=("robot0_eef_pos", "object"), down_dims=(16, 32),
                         diffusion_step_embed_dim=16, num_inference_steps=10, sampler="ddim")  # fmt: skip


def tiny_policy(seed: int = 0, config: DiffusionConfig = CONFIG) -> DiffusionPolicy:
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config, SPEC)
    rng = np.random.default_rng(seed)
    policy.normalizer.fit({
        "robot0_eef_pos": rng.normal(size=(50, 3)), "object": rng.normal(size=(50, 10)),
        "action": rng.uniform(-1, 1, size=(50, 7)),
    })  # fmt: skip
    return policy


def obs_batch(b: int, to: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn((b, to, *v.shape), generator=g) for k, v in SPEC.obs.items()}
