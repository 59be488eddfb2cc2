"""Synthetic episodes with the shapes of real ones, for tests and benchmarks (seeded, no sim)."""

from __future__ import annotations

from typing import Any

import numpy as np

from bus.messages import EpisodeMeta, InitialState, StepBlock
from episodes.format import Episode


def synthetic_episode(
    episode_id: str,
    n_steps: int = 50,
    *,
    task: str = "Lift",
    images: tuple[str, ...] = (),
    image_hw: tuple[int, int] = (84, 84),
    state_dim: int = 32,
    action_dim: int = 7,
    seed: int = 0,
    source: str = "autonomous",
    round: int = 0,
    policy_version: str = "none",
) -> Episode:
    """An episode of ``n_steps`` at 20 Hz: low-dim obs (eef pos/quat, gripper), optional uint8
    images (n, H, W, 3) per name in ``images``, float64 states (n, S), float32 actions (n, Da),
    rewards, and an initial state. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    n = n_steps
    obs: dict[str, np.ndarray[Any, Any]] = {
        "robot0_eef_pos": rng.standard_normal((n, 3)),
        "robot0_eef_quat": rng.standard_normal((n, 4)).astype(np.float32),
        "robot0_gripper_qpos": rng.standard_normal((n, 2)),
    }
    for name in images:
        obs[name] = rng.integers(0, 256, (n, *image_hw, 3), dtype=np.uint8)
    steps = StepBlock(
        t_ns=1_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_000,
        actions=rng.uniform(-1, 1, (n, action_dim)).astype(np.float32),
        obs=obs,
        states=rng.standard_normal((n, state_dim)),
        rewards=(np.arange(n) == n - 1).astype(np.float64),
    )
    meta = EpisodeMeta(
        episode_id=episode_id,
        task=task,
        cell="cell-0",
        source=source,  # type: ignore[arg-type]  # a test helper: any string, checked at run time
        n_steps=n,
        policy_version=policy_version,
        env_success=bool(seed % 2),
        seed=seed,
        round=round,
        started_unix_ns=1_700_000_000_000_000_000,
        ended_unix_ns=1_700_000_000_000_000_000 + n,
        extra={"note": "synthetic"},
    )
    init = InitialState(task=task, flat_state=rng.standard_normal(state_dim), seed=seed)
    return Episode(meta=meta, steps=steps, initial_state=init)
