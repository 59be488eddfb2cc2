"""Chunk transitions for a critic (IDQL): sparse success rewards, terminals and truncation.

One transition per training window (:mod:`learner.dataset`). With t = i + To - 1 the window's
current step (its latest observation), the executed chunk is a_t .. a_{t+Ta-1} (window elements
To-1 .. To+Ta-2: what ``predict_action`` executes) and the next state is the window whose current
step is t' = t + Ta. Windows only reach t_max = L - T + Ta + To - 2 (the actor's chunk of T
actions must fit), so a critic trained on windows knows V only there; a transition whose t'
would lie beyond t_max runs to the episode's end instead (its *tail*), so that every state it
bootstraps from is one the critic is trained on.

Rewards are sparse, from the episode's success: 1 at its *success step*, 0 everywhere else.
The success step is the first step whose recorded reward is >= 1 (robosuite's success reward,
sparse, or shaped with ``reward_scale = 1``), where the episode recorded rewards; otherwise the
last step of an episode whose ``meta.env_success`` is true (autoil's actors record no rewards; a
success stops the episode under the ``any`` rule and keeps only a few frames under ``final``);
an episode without either has none. The recorded rewards win over ``env_success`` where both
exist. The success tags of the success service are not in an episode file: the learner service
passes each episode's newest tag (``labels``), and where one is given it decides success (the
study's sparse reward from the success detector; a real cell has no simulator truth).

* The success step ends the episode for the critic: a transition that reaches it (in its chunk,
  or in its tail) is terminal, ``done`` = 1, its reward gamma^(success - t)
  (``reward_step`` = success - t). Windows whose current step lies after it are no transitions
  (``valid`` = 0; the actor still clones them).
* A failed episode ended by the horizon's time-out: a truncation, not a terminal state. Its
  tail transitions are not terminal and bootstrap from V at the episode's last window (t_max:
  the last state the critic knows, standing in for the state after the time-out), discounted by
  the steps to the time-out, gamma^(L - t) (``bootstrap_steps`` = L - t).
* Every other transition bootstraps gamma^Ta V(window at t + Ta) (``bootstrap_steps`` = Ta).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from episodes.format import Episode

SUCCESS_REWARD = 1.0
"""A recorded reward at or above this marks the success step."""


def success_step(ep: Episode, label: str | None = None) -> int:
    """The step (0-based) at which ``ep`` succeeded for the critic, or -1 (see the module doc).

    ``label``: the episode's newest success tag, where the caller has one (the learner service:
    the success service's verdict, which then decides whether it succeeded; the step is still
    the first recorded reward >= 1, else the last step)."""
    rewards = ep.steps.rewards
    hits = np.flatnonzero(np.asarray(rewards) >= SUCCESS_REWARD) if rewards is not None else None
    if label is not None:
        if label != "success":
            return -1
        return int(hits[0]) if hits is not None and len(hits) else ep.steps.n_steps - 1
    if hits is not None:
        return int(hits[0]) if len(hits) else -1
    return ep.steps.n_steps - 1 if ep.meta.env_success else -1


def success_steps(
    episodes: Sequence[Episode], labels: Mapping[str, str | None] | None = None
) -> np.ndarray:
    """(E,) int64 :func:`success_step` of every episode (``labels``: tag by episode id)."""
    labels = labels or {}
    return np.array(
        [success_step(ep, labels.get(ep.meta.episode_id)) for ep in episodes], dtype=np.int64
    )


def chunk_transitions(
    current: np.ndarray,
    success: np.ndarray,
    length: np.ndarray,
    n_obs_steps: int,
    horizon: int,
    n_action_steps: int,
) -> dict[str, np.ndarray]:
    """The transitions of B windows, given per window its current step t (B,), its episode's
    success step (B,) (-1: none) and length L (B,); see the module docstring.

    Returns (B,) arrays: ``reward_step`` int64 (steps from t to the success step where this
    transition reaches it, else -1), ``bootstrap_steps`` int64 (n of the gamma^n V(s') term; 0
    where done), ``done``, ``valid`` float32, and ``next_steps`` (B,To) int64: the next window's
    observation steps relative to the episode start, clipped to [0, L-1] as windows are.
    """
    to, ta = n_obs_steps, n_action_steps
    t_max = length - horizon + ta + to - 2
    tail = current + ta > t_max
    has = success >= 0
    reaches = has & (current <= success) & ((success < current + ta) | tail)
    valid = ~has | (current <= success)
    nxt = np.where(tail, t_max, current + ta)
    bootstrap = np.where(reaches, 0, np.where(tail, length - current, ta))
    steps = np.clip(nxt[:, None] - to + 1 + np.arange(to)[None, :], 0, length[:, None] - 1)
    return {
        "reward_step": np.where(reaches, success - current, -1),
        "bootstrap_steps": bootstrap.astype(np.int64),
        "done": reaches.astype(np.float32),
        "valid": valid.astype(np.float32),
        "next_steps": steps,
    }
