"""Splitting an episode into the ``EpisodeChunk`` s that travel to the store."""

from __future__ import annotations

import math

from bus.messages import EpisodeChunk, EpisodeMeta, InitialState, StepBlock


def slice_steps(steps: StepBlock, a: int, b: int) -> StepBlock:
    """Rows a..b (exclusive) of a step block (numpy views, no copy)."""
    return StepBlock(
        t_ns=steps.t_ns[a:b],
        actions=steps.actions[a:b],
        obs={k: v[a:b] for k, v in steps.obs.items()},
        states=None if steps.states is None else steps.states[a:b],
        rewards=None if steps.rewards is None else steps.rewards[a:b],
    )


def split_episode(
    meta: EpisodeMeta, steps: StepBlock, initial_state: InitialState | None, chunk_steps: int = 50
) -> list[EpisodeChunk]:
    """Split an episode's n steps into ceil(n / chunk_steps) chunks, seq 0..k.

    The last chunk is final and carries ``meta`` and ``initial_state``; 0 steps give one final
    chunk with the (empty) block. Raises ValueError when ``meta.n_steps`` differs from n.
    """
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
    n = steps.n_steps
    if meta.n_steps != n:
        raise ValueError(f"meta.n_steps is {meta.n_steps} but the step block has {n} steps")
    k = max(1, math.ceil(n / chunk_steps))
    return [
        EpisodeChunk(
            episode_id=meta.episode_id,
            seq=seq,
            final=seq == k - 1,
            steps=slice_steps(steps, seq * chunk_steps, min(n, (seq + 1) * chunk_steps)),
            meta=meta if seq == k - 1 else None,
            initial_state=initial_state if seq == k - 1 else None,
        )
        for seq in range(k)
    ]
