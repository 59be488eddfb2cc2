"""Training windows from episodes, with Diffusion Policy's padding semantics.

Every episode of length L yields the windows starting at i = -pad_before .. L - T + pad_after
(pad_before = To - 1, pad_after = Ta - 1, T = horizon), and element j of a window is the step
clip(i + j, 0, L - 1) of its episode: before the start the first frame (observation and action)
is repeated, after the end the last. Observations are returned for the first To steps of a window
only (the policy conditions on those), actions for all T.

Batches are numpy: {"obs": {key: (B,To,...)}, "action": (B,T,Da) float32}. A policy with a
critic (IDQL) also asks for ``transition_batch(ids)``: each window's chunk transition (sparse
success reward, done, next observation window; :mod:`learner.transitions`), computed only then.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from bus.messages import PolicySpec, TensorSpec
from episodes.format import Episode, read_episode
from episodes.meta_record import episode_action_space
from episodes.trials import trial_order_key
from learner.transitions import chunk_transitions, success_steps


@dataclass(frozen=True)
class DataConfig:
    """The ``[data]`` table: which episodes train the policy and how they are mixed."""

    tasks: tuple[str, ...] = ()
    """Only episodes of these tasks (empty: every task found)."""
    sources: tuple[str, ...] = ("human", "autonomous")
    """Episode sources to use (``human``, ``autonomous``, ``evaluation``)."""
    autonomous_filter: Literal["success", "all"] = "success"
    """Filter F on autonomous episodes: successes only (by the episode's env_success), or all."""
    mixture: Literal["aggregate", "weighted"] = "aggregate"
    """``aggregate``: every window equally likely; ``weighted``: pick a source by ``weights``
    first, then a window of it."""
    weights: Mapping[str, float] = field(default_factory=dict)
    """Per-source weights for ``weighted``, e.g. {human = 0.5, autonomous = 0.5}."""
    max_episodes: int = 0
    """Use at most this many episodes per source, the first by file name (0: all)."""


def find_episode_files(root: Path) -> list[Path]:
    """Every ``*.mcap`` below ``root``, sorted: a store root (``ROOT/episodes/<task>/<id>.mcap``)
    or a plain directory of episode files (``autoil demo --out``); ``.partial`` files are
    skipped."""
    root = Path(root)
    base = root / "episodes" if (root / "episodes").is_dir() else root
    return sorted(p for p in base.rglob("*.mcap") if p.is_file())


def select_episodes(episodes: Sequence[Episode], cfg: DataConfig) -> list[Episode]:
    """The episodes ``cfg`` admits (task, source, filter F, max_episodes), in input order."""
    out, counts = [], {}
    for ep in episodes:
        m = ep.meta
        if (cfg.tasks and m.task not in cfg.tasks) or m.source not in cfg.sources or m.n_steps == 0:
            continue
        if m.source == "autonomous" and cfg.autonomous_filter == "success" and not m.env_success:
            continue
        if cfg.max_episodes and counts.get(m.source, 0) >= cfg.max_episodes:
            continue
        counts[m.source] = counts.get(m.source, 0) + 1
        out.append(ep)
    return out


def first_kept_per_round(rows: Sequence, k: int) -> list:
    """The first ``k`` of ``rows`` (index rows with a ``round``, in commit order) of each round:
    ``recipe.n_autonomous_kept``'s selection (a collection batch may overshoot K), applied by
    the learner service and checked by the recipe's conductor with this one function. By the
    rollouts' seeds (a fleet's leased trials and local cells alike), so that which cell
    committed first does not change which K are kept; rows without a seed last, in commit
    order."""
    per_round: dict[int, list] = {}
    for row in sorted(rows, key=trial_order_key):  # by seed: not who came first
        per_round.setdefault(row.round, []).append(row)
    return [row for rows_of in per_round.values() for row in rows_of[:k]]


def training_order(episodes: Sequence[Episode]) -> list[Episode]:
    """``episodes`` by (source, round, initial-state seed, id): an order that does not depend
    on which cell committed first. Episode ids begin with their commit time, so in file order
    two runs of one config (the same seeds, the same demonstrations) trained on the same
    episodes in another order — and, with the same training seed, drew other windows (two study
    grids' pi_0 on one config: 20/50 and 10/50). Episodes without a seed go last, by id."""
    return sorted(
        episodes,
        key=lambda e: (
            e.meta.source,
            e.meta.round,
            e.meta.seed is None,
            e.meta.seed or 0,
            e.meta.episode_id,
        ),
    )


def load_episodes(root: Path, cfg: DataConfig) -> list[Episode]:
    """Read and select the episodes under ``root`` (see :func:`find_episode_files`), in
    :func:`training_order`."""
    return training_order(select_episodes([read_episode(p) for p in find_episode_files(root)], cfg))


class WindowDataset:
    """All windows of a list of episodes; ``batch(ids)`` gathers them (vectorised)."""

    def __init__(
        self,
        episodes: Sequence[Episode],
        obs_keys: Sequence[str],
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        labels: Mapping[str, str | None] | None = None,
    ):
        """``labels``: the newest success tag by episode id, where known (the learner service's
        selection): the critic's sparse reward follows it (learner.transitions)."""
        if not episodes:
            raise ValueError("no episodes to train on")
        self.obs_keys = tuple(obs_keys)
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        for ep in episodes:
            missing = [k for k in self.obs_keys if k not in ep.steps.obs]
            if missing:
                raise KeyError(f"episode {ep.meta.episode_id} has no observation {missing[0]!r}")
        spaces = {ep.meta.episode_id: episode_action_space(ep.meta.extra) for ep in episodes}
        if len(set(spaces.values())) > 1:
            by = {v: k for k, v in spaces.items()}
            raise ValueError(
                f"episodes of two action spaces in one training set: "
                f"{by['delta']} (delta) and {by['absolute']} (absolute)"
            )
        self.action_space = next(iter(spaces.values()))
        """The action space of every episode (actors.sim.action_space)."""
        self.obs = {k: np.concatenate([ep.steps.obs[k] for ep in episodes]) for k in self.obs_keys}
        self.actions = np.concatenate([ep.steps.actions for ep in episodes]).astype(np.float32)
        lengths = np.array([ep.steps.n_steps for ep in episodes], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        pad_before, pad_after = n_obs_steps - 1, n_action_steps - 1
        ep_of, first = [], []
        for e, length in enumerate(lengths):
            i = np.arange(-pad_before, length - horizon + pad_after + 1)
            ep_of.append(np.full(len(i), e))
            first.append(i)
        self.window_episode = np.concatenate(ep_of)
        """(N,) index of each window's episode."""
        self.window_first = np.concatenate(first)
        """(N,) first step of each window relative to its episode start (may be negative)."""
        self.episode_start, self.episode_length = starts, lengths
        self.episode_source = np.array([ep.meta.source for ep in episodes])
        self.window_source = self.episode_source[self.window_episode]
        """(N,) source (``human`` ...) of each window."""
        self.episode_success = success_steps(episodes, labels)
        """(E,) step at which each episode succeeded, -1 for none (learner.transitions)."""

    def __len__(self) -> int:
        return len(self.window_first)

    def _steps(self, ids: np.ndarray, n: int) -> np.ndarray:
        """(B, n) flat step indices of the first n elements of windows ``ids``, edge-padded."""
        e = self.window_episode[ids]
        rel = self.window_first[ids][:, None] + np.arange(n)[None, :]
        rel = np.clip(rel, 0, self.episode_length[e][:, None] - 1)
        return self.episode_start[e][:, None] + rel

    def batch(self, ids: np.ndarray) -> dict[str, object]:
        """{"obs": {key: (B,To,...)}, "action": (B,T,Da)} for window indices ``ids`` (B,)."""
        ids = np.asarray(ids, dtype=np.int64)
        obs_idx = self._steps(ids, self.n_obs_steps)
        return {
            "obs": {k: v[obs_idx] for k, v in self.obs.items()},
            "action": self.actions[self._steps(ids, self.horizon)],
        }

    def transition_batch(self, ids: np.ndarray) -> dict[str, object]:
        """The chunk transitions of windows ``ids`` (B,) (learner.transitions.chunk_transitions):
        {"reward_step", "bootstrap_steps", "done", "valid": (B,), "next_obs": {key: (B,To,...)}}."""
        ids = np.asarray(ids, dtype=np.int64)
        e = self.window_episode[ids]
        current = self.window_first[ids] + self.n_obs_steps - 1
        tr = chunk_transitions(
            current,
            self.episode_success[e],
            self.episode_length[e],
            self.n_obs_steps,
            self.horizon,
            self.n_action_steps,
        )
        flat = self.episode_start[e][:, None] + tr.pop("next_steps")
        return {**tr, "next_obs": {k: v[flat] for k, v in self.obs.items()}}

    def stats_data(self) -> dict[str, np.ndarray]:
        """Arrays to fit the normaliser on: every step of every low-dim key, and every action."""
        return {**self.obs, "action": self.actions}

    def spec(self, image_keys: Sequence[str] = (), algorithm: str = "diffusion") -> PolicySpec:
        """The PolicySpec of an ``algorithm`` policy trained on these windows (obs keys incl.
        ``image_keys``)."""
        obs = {
            k: TensorSpec(tuple(int(n) for n in v.shape[1:]), v.dtype.name)
            for k, v in self.obs.items()
            if k in self.obs_keys
        }
        missing = [k for k in image_keys if k not in obs]
        if missing:
            raise KeyError(f"image key {missing[0]!r} is not among the dataset's keys")
        return PolicySpec(
            obs=obs,
            action_dim=int(self.actions.shape[1]),
            n_obs_steps=self.n_obs_steps,
            horizon=self.horizon,
            n_action_steps=self.n_action_steps,
            algorithm=algorithm,
            action_space=self.action_space,
        )
