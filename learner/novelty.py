"""Novelty reweighting: an ensemble's disagreement scores autonomous windows (the study's strategy).

An ensemble of N Diffusion Policies trained on the same data with different seeds agrees where
that data reached and disagrees where it did not. For every window the learner samples (an
observation history, ``learner.dataset.WindowDataset``):

* **action novelty** = the sum over the predicted chunk's action dimensions (Ta steps x Da) of
  the variance across members of each member's *mean* predicted action, the mean taken over
  ``samples`` seeded denoising runs per member (so sampling noise is averaged out before the
  members are compared);
* **embedding novelty** = the sum over embedding dimensions of the variance across members of
  their observation embeddings. For image policies that is the observation encoder's output
  (the image features; the low-dim part is the shared normaliser and adds nothing). A low-dim
  policy's encoder *is* that normaliser, the same for every member trained on the same data, so
  its first learned function of the observation stands in: the FiLM scale and bias of the
  U-Net's first residual block at diffusion step 0.

The next policy then samples each autonomous window with weight proportional to
``exp(novelty / beta)`` (:func:`novelty_weights`; normalised to mean 1 over the autonomous
windows, human windows keep weight 1, and the human/autonomous split still follows ``[data]``).
The scores and weights are written per window (:func:`save_scores`) so a report can plot them,
with the weights' effective sample size.

Configured by a ``[novelty]`` table (:class:`NoveltyConfig`); ``autoil train --novelty-ensemble
CKPT ...`` applies it (:func:`weight_by_ensemble`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from bus.errors import ConfigError
from learner.dataset import WindowDataset

KINDS = ("action", "embedding")
COLLAPSED_ESS_FRACTION = 0.05
"""Weights whose effective sample size is below this fraction of the autonomous windows are
said to have collapsed (a beta small against how far the top scores lie above the mean): warned
in the learner's log and flagged in the run's report."""


def collapse_advice(metrics: dict[str, float]) -> str:
    """Why collapsed weights collapsed, from a training's ``novelty/*`` metrics, and what beta
    would not: the most novel window weighs ``exp((max - mean) / beta)`` times a window of mean
    novelty, so a heavy tail (max far above mean + sd) needs beta near ``max - mean``, not the
    sd (measured: embedding scores mean 75, sd 204, max 2624 collapsed at beta 200 too)."""
    mean, top, beta = (metrics.get(f"novelty/{k}", 0.0) for k in ("mean", "max", "beta"))
    over = (top - mean) / beta if beta > 0 else float("inf")
    ratio = f"{np.exp(over):.3g}" if over < 50 else f"e^{over:.0f}"
    return (
        f"the most novel window lies {top - mean:.4g} above the mean novelty ({mean:.4g}; "
        f"sd {metrics.get('novelty/sd', 0.0):.3g}), so with beta {beta:g} it weighs {ratio} "
        f"times an average one; a beta near {top - mean:.3g} keeps it within e times"
    )


log = logging.getLogger("autoil.learner.novelty")


@dataclass(frozen=True)
class NoveltyConfig:
    """The ``[novelty]`` table."""

    members: int = 3
    """N: ensemble size (the study: 3). ``autoil train --novelty-ensemble`` takes N checkpoints."""
    kind: Literal["action", "embedding"] = "action"
    """Which disagreement scores a window (module docstring)."""
    beta: float = 1.0
    """Temperature of ``exp(novelty / beta)``: small beta concentrates the weight on the most
    novel windows, large beta tends to uniform."""
    samples: int = 4
    """Denoising runs per member and window for action novelty (their mean is compared)."""
    batch_size: int = 256
    """Windows scored at once."""
    seed: int = 0
    """Seeds the denoising noise (scores are a function of the checkpoints and the data)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"novelty.kind: {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.members < 2:
            raise ConfigError(f"novelty.members = {self.members}: an ensemble needs at least 2")
        if not self.beta > 0:
            raise ConfigError(f"novelty.beta = {self.beta}: must be > 0")
        if self.samples < 1 or self.batch_size < 1:
            raise ConfigError("novelty.samples and novelty.batch_size must be >= 1")


def _film_embedding(policy: Any, cond: torch.Tensor) -> torch.Tensor:
    """(B, 2C) FiLM scale and bias of the U-Net's first residual block at diffusion step 0."""
    unet = policy.model
    t = torch.zeros(cond.shape[0], dtype=torch.long, device=cond.device)
    full = torch.cat([unet.diffusion_step_encoder(t).to(cond.dtype), cond], -1)
    return unet.down_modules[0][0].cond_encoder(full)


@torch.no_grad()
def _member_outputs(
    policy: Any, obs: Mapping[str, torch.Tensor], cfg: NoveltyConfig, seed: int
) -> torch.Tensor:
    """(B, D) what one member contributes for ``obs``: its mean action chunk or its embedding."""
    gen = torch.Generator().manual_seed(seed)
    if cfg.kind == "action":
        runs = [policy.predict_action(obs, generator=gen) for _ in range(cfg.samples)]
        return torch.stack(runs).mean(0).flatten(1)
    cond = policy._global_cond(obs, gen)
    if policy.config.image_keys:
        return cond
    return _film_embedding(policy, cond)


def score_windows(
    members: Sequence[Any], dataset: WindowDataset, ids: np.ndarray, cfg: NoveltyConfig
) -> np.ndarray:
    """(len(ids),) float64 novelty of windows ``ids`` of ``dataset`` under the ensemble."""
    if len(members) < 2:
        raise ValueError(f"novelty needs an ensemble of >= 2 policies, got {len(members)}")
    algos = {getattr(m, "ALGORITHM", None) for m in members}
    if algos != {"diffusion"}:
        raise ValueError(
            f"novelty scores Diffusion Policy ensembles; got {sorted(map(str, algos))}"
        )
    for m in members:
        m.eval()
    ids = np.asarray(ids, dtype=np.int64)
    out = np.empty(len(ids), dtype=np.float64)
    for start in range(0, len(ids), cfg.batch_size):
        chunk = ids[start : start + cfg.batch_size]
        obs = {k: torch.as_tensor(v) for k, v in dataset.batch(chunk)["obs"].items()}
        # every member sees the same noise (same seed per batch): differences are the members'
        per = torch.stack([_member_outputs(m, obs, cfg, cfg.seed + start) for m in members])
        out[start : start + len(chunk)] = per.double().var(0, unbiased=False).sum(1).numpy()
    return out


def novelty_weights(dataset: WindowDataset, scores: np.ndarray, beta: float) -> np.ndarray:
    """(N,) per-window sampling weights for the whole ``dataset``: ``exp(novelty / beta)`` over
    its autonomous windows (``scores``: theirs, in window order), normalised to mean 1 there;
    every other window 1."""
    auto = np.flatnonzero(dataset.window_source == "autonomous")
    if len(scores) != len(auto):
        raise ValueError(f"{len(scores)} scores for {len(auto)} autonomous windows")
    weights = np.ones(len(dataset), dtype=np.float64)
    if len(auto):
        z = (np.asarray(scores, dtype=np.float64) - np.max(scores)) / beta  # no overflow
        w = np.exp(z)
        weights[auto] = w / w.mean()
    return weights


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's (sum w)^2 / sum w^2: how many equally weighted samples the weights are worth."""
    w = np.asarray(weights, dtype=np.float64)
    return float(w.sum() ** 2 / np.square(w).sum()) if len(w) else 0.0


def save_scores(
    path: Path | None,
    dataset: WindowDataset,
    episode_ids: Sequence[str],
    scores: np.ndarray,
    weights: np.ndarray,
    cfg: NoveltyConfig,
) -> dict[str, float]:
    """Write the autonomous windows' episode id, first step, novelty and weight to ``path``
    (``.npz``; None: nothing written); returns summary figures (also the training record's
    ``novelty/*`` metrics)."""
    auto = np.flatnonzero(dataset.window_source == "autonomous")
    ids = np.asarray(episode_ids)[dataset.window_episode[auto]]
    if path is not None:
        np.savez(
            path,
            episode_id=ids,
            window_first=dataset.window_first[auto],
            novelty=np.asarray(scores, dtype=np.float64),
            weight=weights[auto],
            kind=cfg.kind,
            beta=cfg.beta,
        )
    w = weights[auto]
    return {
        "novelty/windows": float(len(auto)),
        "novelty/mean": float(np.mean(scores)) if len(auto) else 0.0,
        "novelty/max": float(np.max(scores)) if len(auto) else 0.0,
        "novelty/ess": effective_sample_size(w),
        "novelty/ess_fraction": effective_sample_size(w) / len(auto) if len(auto) else 0.0,
        "novelty/beta": float(cfg.beta),
        "novelty/sd": float(np.std(scores)) if len(auto) else 0.0,
    }


def weight_by_ensemble(
    dataset: WindowDataset,
    episode_ids: Sequence[str],
    checkpoints: Sequence[Path],
    cfg: NoveltyConfig,
    path: Path | None,
) -> tuple[Any, dict[str, float]]:
    """(sample_weight, metrics) for training on ``dataset``: the ensemble saved at
    ``checkpoints`` (``cfg.members`` of them) scores its autonomous windows, the scores become
    weights, and both are written to ``path`` (None: not written)."""
    from policies.checkpoint import load_checkpoint

    if len(checkpoints) != cfg.members:
        raise ConfigError(
            f"--novelty-ensemble has {len(checkpoints)} checkpoints, [novelty] "
            f"members = {cfg.members}"
        )
    members = [load_checkpoint(p)[0] for p in checkpoints]
    for ckpt, m in zip(checkpoints, members):
        missing = sorted(set(m.config.input_keys) - set(dataset.obs_keys))
        if missing or m.config.n_obs_steps != dataset.n_obs_steps:
            raise ValueError(
                f"ensemble member {ckpt} needs observations {m.config.input_keys} "
                f"x {m.config.n_obs_steps} steps; the data has {dataset.obs_keys} "
                f"x {dataset.n_obs_steps}"
            )
    auto = np.flatnonzero(dataset.window_source == "autonomous")
    if not len(auto):
        raise ValueError("--novelty-ensemble: the selection has no autonomous windows to weight")
    scores = score_windows(members, dataset, auto, cfg)
    weights = novelty_weights(dataset, scores, cfg.beta)
    metrics = save_scores(path, dataset, episode_ids, scores, weights, cfg)
    if metrics["novelty/ess_fraction"] < COLLAPSED_ESS_FRACTION:
        log.warning(
            "novelty weights collapsed: effective sample size %.1f of %d autonomous windows: %s",
            metrics["novelty/ess"],
            len(auto),
            collapse_advice(metrics),
        )
    return WindowWeights(weights), metrics


@dataclass(frozen=True)
class WindowWeights:
    """``sample_weight`` of the mixture sampler: each window's weight, by window id. A class,
    not a closure, so it pickles (the learner under torchrun broadcasts it to every rank)."""

    weights: np.ndarray

    def __call__(self, ids: np.ndarray) -> np.ndarray:
        return self.weights[ids]
