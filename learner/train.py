"""The Diffusion Policy training loop (CleanRL style: config, setup, loop, logging).

    episodes -> WindowDataset -> MixtureSampler -> compute_loss -> AdamW -> EMA -> checkpoints

Modes: ``scratch``; ``finetune`` (weights and normaliser from ``init_checkpoint``; the data's
spec must match it); ``pretrain_finetune`` (``pretrain_steps`` from scratch on the autonomous
episodes only, normaliser fitted on the whole dataset; at the switch the pre-trained EMA weights
are written as a checkpoint of their own, and ``steps`` on the mixture fine-tune from exactly
those weights with a fresh optimizer, EMA and warm-up + cosine schedule, as ``finetune`` from
that checkpoint would; the final checkpoint names it as its parent). The EMA weights are what is
evaluated and saved. Training is resumable: rerunning with the same OUT continues from ``OUT/state``
(same config hash required).
Two optional policy hooks (policies.algorithms): a policy with ``NEEDS_TRANSITIONS = True`` gets
``dataset.transition_batch(ids)`` merged into every batch, and ``policy.after_step()``, where
defined, runs after every optimizer step (IDQL: Polyak update of its target networks). AdamW
gets only the parameters that require gradients (target networks are parameters that do not).
Metrics: ``losses/train``, ``charts/lr``, ``charts/ema_decay``, ``timing/samples_per_s``, and
``losses/<term>`` for each term of a policy that exposes ``last_terms`` (IDQL: actor, v, q).
Under ``torchrun`` the loop runs data-parallel with the global batch of one process
(learner.distributed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from bus.config import ConfigError, build, config_hash, load, to_plain
from learner.dataset import DataConfig, WindowDataset
from learner.distributed import from_env, local_device
from learner.sampler import MixtureSampler, SampleWeight
from learner.state import load_state, save_state
from policies.act.policy import ACTConfig
from policies.algorithms import algorithm_of, classes
from policies.checkpoint import CheckpointMeta, check_spec, load_checkpoint, save_checkpoint
from policies.diffusion import DiffusionConfig
from policies.diffusion.ema import EMA
from policies.idql.policy import IDQLConfig


@dataclass(frozen=True)
class TrainConfig:
    """The ``[train]`` table."""

    mode: Literal["scratch", "finetune", "pretrain_finetune"] = "scratch"
    """scratch | finetune (from ``init_checkpoint``) | pretrain_finetune (autonomous, then mix)."""
    init_checkpoint: str = ""
    """finetune: the parent checkpoint (.safetensors with its .json)."""
    steps: int = 1000
    """Gradient steps (the finetuning phase's in pretrain_finetune)."""
    pretrain_steps: int = 0
    """pretrain_finetune: gradient steps on the autonomous episodes first."""
    batch_size: int = 256
    """Windows per gradient step (reference: 256 low-dim, 64 image)."""
    lr: float = 1e-4
    """AdamW peak learning rate."""
    betas: tuple[float, float] = (0.95, 0.999)
    """AdamW betas."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    lr_warmup_steps: int = 500
    """Linear warm-up steps before the cosine decay to 0."""
    ema_power: float = 0.75
    """EMA warm-up power."""
    ema_max_decay: float = 0.9999
    """EMA maximum decay."""
    seed: int = 42
    """Seeds weights, noise and the sampler."""
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    """Where to train; auto: cuda when available."""
    bf16: bool | Literal["auto"] = "auto"
    """bf16 autocast of the forward pass (weights stay float32): true on any device (on a CPU
    without bf16 units it is slow, not wrong), false never, "auto" on CUDA only. The choice made
    is in the checkpoint's metrics (``train/bf16``)."""
    compile: bool | Literal["auto"] = False
    """torch.compile the U-Net: true on any device (an error if the compiler cannot), false
    never, "auto" on CUDA only. Recorded as ``train/compiled``."""
    num_threads: int = 2
    """torch CPU threads (0: torch's default)."""
    checkpoint_every: int = 0
    """Write a checkpoint (and resumable state) every N steps (0: only at the end)."""
    log_every: int = 50
    """Steps between metric records."""


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment = one TOML file with tables [policy], [train], [data]."""

    policy: DiffusionConfig | ACTConfig | IDQLConfig = field(default_factory=DiffusionConfig)
    """``[policy]``: its ``algorithm`` key (policies.algorithms) picks the class."""
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)


SERVICE_TABLES = (
    "recipe",
    "bus",
    "actor",
    "store",
    "success",
    "learner",
    "reset",
    "viewer",
    "policy_b",
    "train_b",
    "novelty",
)
"""Tables of one experiment file that belong to other components (each checks its own; the
recipe's algorithm B, learner.variants, is read by ``autoil learner --variant b``)."""


def load_experiment(data: Mapping[str, Any]) -> ExperimentConfig:
    """ExperimentConfig from parsed TOML; an unknown table or key is a ConfigError."""
    unknown = sorted(set(data) - {"policy", "train", "data", *SERVICE_TABLES})
    if unknown:
        raise ConfigError(
            f"unknown config table [{unknown[0]}] (known: policy, train, data, "
            f"{', '.join(SERVICE_TABLES)})"
        )
    return ExperimentConfig(
        load_policy_config(data.get("policy", {})),
        load(TrainConfig, data, "train"),
        load(DataConfig, data, "data"),
    )


def load_policy_config(table: Mapping[str, Any]) -> DiffusionConfig | ACTConfig | IDQLConfig:
    """The ``[policy]`` table: ``algorithm`` (default ``diffusion``) picks the config class, the
    other keys are that class's (unknown keys are a ConfigError)."""
    if not isinstance(table, Mapping):
        raise ConfigError("[policy] must be a table")
    rest = dict(table)
    algorithm = rest.pop("algorithm", "diffusion")
    try:
        config_cls, _ = classes(algorithm)
    except ValueError as exc:
        raise ConfigError(f"policy.algorithm: {exc}") from exc
    return build(config_cls, rest, "policy")


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine to 0 at ``total``."""
    if step < warmup:
        return step / max(1, warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def resolve_switch(value: bool | str, device: torch.device) -> bool:
    """A ``bool | "auto"`` setting on ``device``: "auto" means on CUDA only."""
    return device.type == "cuda" if value == "auto" else bool(value)


def to_torch(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Numpy arrays (and tables of them: ``obs``, ``next_obs``) -> tensors on ``device``."""

    def one(v: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(v)).to(device, non_blocking=True)

    return {
        k: {n: one(a) for n, a in v.items()} if isinstance(v, Mapping) else one(v)
        for k, v in batch.items()
    }


def make_optimizer(policy: torch.nn.Module, tc: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the parameters that require gradients (not IDQL's target networks)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)


def next_batch(
    dataset: WindowDataset, ids: np.ndarray, policy: Any, device: torch.device
) -> dict[str, Any]:
    """The windows ``ids`` as tensors, with their transitions if the policy needs them."""
    batch = dataset.batch(ids)
    if getattr(policy, "NEEDS_TRANSITIONS", False):
        batch = {**batch, **dataset.transition_batch(ids)}
    return to_torch(batch, device)


def make_sampler(
    dataset: WindowDataset,
    cfg: DataConfig,
    seed: int,
    only: str | None = None,
    sample_weight: SampleWeight | None = None,
) -> MixtureSampler:
    """The mixture of ``cfg``; ``only`` restricts it to one source (pretraining)."""
    if only is not None:
        if not np.any(dataset.window_source == only):
            raise ValueError(f"no {only} episodes to pretrain on")
        base = sample_weight or (lambda ids: np.ones(len(ids)))
        return MixtureSampler(
            dataset.window_source,
            seed=seed,
            sample_weight=lambda ids: base(ids) * (dataset.window_source[ids] == only),
        )
    weights = dict(cfg.weights) if cfg.mixture == "weighted" else None
    if weights:
        check_weighted_sources(dataset, cfg)
    return MixtureSampler(
        dataset.window_source, weights=weights, sample_weight=sample_weight, seed=seed
    )


def check_weighted_sources(dataset: WindowDataset, cfg: DataConfig) -> None:
    """ValueError naming the source and the selection when a source with weight > 0 has no
    episodes in ``dataset`` (a weighted mixture is never quietly renormalised)."""
    have = {
        str(s): int(np.sum(dataset.window_source == s))
        for s in sorted(set(dataset.window_source.tolist()))
    }
    for source, w in cfg.weights.items():
        if w > 0 and not have.get(source):
            raise ValueError(
                f"data.mixture = 'weighted': source {source!r} (weight {w:g}) has no episodes in "
                f"the selection (data.sources = {list(cfg.sources)}, data.tasks = "
                f"{list(cfg.tasks) or 'all'}, data.autonomous_filter = {cfg.autonomous_filter!r}; "
                f"windows per source: {have or 'none'}): collect some, or set its weight to 0"
            )


def build_policy(cfg: ExperimentConfig, dataset: WindowDataset) -> tuple[Any, tuple[str, ...]]:
    """(policy, parents): fresh with the normaliser fitted on the data, or the finetune parent."""
    spec = dataset.spec(cfg.policy.image_keys, algorithm_of(cfg.policy))
    if cfg.train.mode != "finetune":
        policy = classes(algorithm_of(cfg.policy))[1](cfg.policy, spec)
        stats = dataset.stats_data()
        if getattr(policy, "action_repr", None) is not None:  # what the normaliser sees
            stats["action"] = policy.action_repr.encode_np(stats["action"])
        policy.normalizer.fit(
            {k: stats[k] for k in policy.normalized_keys}, cfg.policy.normalization
        )
        return policy, ()
    if not cfg.train.init_checkpoint:
        raise ConfigError("train.mode = finetune needs train.init_checkpoint")
    parent, meta = load_checkpoint(Path(cfg.train.init_checkpoint))
    check_spec(
        meta.spec,
        {k: (v.shape, v.dtype) for k, v in spec.obs.items()},
        spec.action_dim,
        spec.action_space,
    )
    if parent.config.input_keys != cfg.policy.input_keys:
        raise ConfigError("finetune: [policy] keys differ from the parent checkpoint's")
    if parent.ALGORITHM != algorithm_of(cfg.policy):
        raise ConfigError(
            f"finetune: the parent checkpoint is {parent.ALGORITHM!r}, [policy] "
            f"is {algorithm_of(cfg.policy)!r}"
        )
    mine = getattr(cfg.policy, "action_rotation", "axis_angle")
    theirs = getattr(parent.config, "action_rotation", "axis_angle")
    if theirs != mine:
        raise ConfigError(
            f"finetune: the parent checkpoint models rotations as {theirs!r}, [policy] as {mine!r}"
        )
    return parent.train(), (meta.version,)


@dataclass
class TrainResult:
    checkpoint: CheckpointMeta | None
    """The final checkpoint; None on the ranks > 0 of a torchrun group (rank 0 writes it)."""
    metrics: dict[str, float]
    wall_s: float


def train(
    cfg: ExperimentConfig,
    dataset: WindowDataset,
    out_dir: Path,
    sample_weight: SampleWeight | None = None,
    progress: bool = True,
    log: Callable[[dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train on ``dataset``; checkpoints go to ``OUT/checkpoints``. Blocks until done."""
    tc = cfg.train
    # --- setup ---------------------------------------------------------------------------
    if tc.num_threads:
        torch.set_num_threads(tc.num_threads)
    torch.manual_seed(tc.seed)
    device = local_device(pick_device(tc.device))
    dist = from_env(device)  # torchrun's data-parallel group, if any (learner.distributed)
    if dist.active and algorithm_of(cfg.policy) != "diffusion":
        raise ConfigError(
            f"data-parallel training (torchrun) supports Diffusion Policy only; "
            f"[policy] is {algorithm_of(cfg.policy)!r}: run one process"
        )
    lo, hi = dist.rows(tc.batch_size)
    policy, parents = build_policy(cfg, dataset)
    policy.to(device).train()
    ema = EMA(policy, power=tc.ema_power, max_value=tc.ema_max_decay)
    optimizer = make_optimizer(policy, tc)
    after_step = getattr(policy, "after_step", None)
    pre = tc.pretrain_steps if tc.mode == "pretrain_finetune" else 0
    if tc.mode == "pretrain_finetune" and pre < 1:
        raise ConfigError("train.mode = pretrain_finetune needs train.pretrain_steps >= 1")
    samplers = {"mix": make_sampler(dataset, cfg.data, tc.seed, None, sample_weight)}
    if pre:
        samplers["pre"] = make_sampler(dataset, cfg.data, tc.seed + 1, "autonomous", sample_weight)
    total, chash = pre + tc.steps, resume_hash(cfg)
    out_dir = Path(out_dir)
    step = 0
    info = load_state(out_dir, policy, ema.averaged, optimizer) if dist.main else None
    if dist.active:  # rank 0's weights, optimiser state and progress everywhere
        info = dist.broadcast_object(info)
        dist.broadcast_module(policy)
        dist.broadcast_module(ema.averaged)
        if info is not None:
            optimizer.load_state_dict(dist.broadcast_object(optimizer.state_dict()))
    if info is not None:
        if info["config_hash"] != chash:
            raise ConfigError(f"{out_dir}/state belongs to another config; use a new --out")
        step, ema.optimization_step = info["step"], info["ema_step"]
        for name, s in info["samplers"].items():
            samplers[name].set_state(s)
    use_bf16, use_compile = resolve_switch(tc.bf16, device), resolve_switch(tc.compile, device)
    if use_compile:
        policy.model.compile()
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=use_bf16)
    applied = {
        "train/bf16": float(use_bf16),
        "train/compiled": float(use_compile),
        "train/threads": float(torch.get_num_threads()),
    }
    # --- loop ----------------------------------------------------------------------------
    t0, window_t, window_loss, window_n = time.monotonic(), time.monotonic(), 0.0, 0
    window_parts: dict[str, float] = {}  # a policy's loss terms (``policy.last_terms``)
    metrics: dict[str, float] = dict(applied)
    # no tqdm object at all without progress: even a disabled bar starts tqdm's monitor thread
    bar = (
        tqdm(total=total, initial=step, desc="train", unit="step")
        if progress and dist.main
        else None
    )
    params = [p for p in policy.parameters() if p.requires_grad]

    def snapshot() -> CheckpointMeta | None:
        if not dist.main:
            return None
        save_state(
            out_dir,
            policy,
            ema.averaged,
            optimizer,
            {
                "step": step,
                "ema_step": ema.optimization_step,
                "config_hash": chash,
                "parents": list(parents),
                "phase": phase,
                "loss_curve": curve,
                "samplers": {n: s.state() for n, s in samplers.items()},
            },
        )
        return save_checkpoint(
            out_dir / "checkpoints",
            ema.averaged,
            step=step,
            parents=parents,
            config=to_plain(cfg),
            metrics=metrics,
        )

    phase = "pretrain" if pre else "train"
    curve = [[0.0, 0] for _ in range(10)]  # loss sum and count per tenth of the steps
    if info is not None:
        parents, phase = tuple(info.get("parents", parents)), info.get("phase", phase)
        curve = info.get("loss_curve", curve)
    checkpoint = None
    while step < total:
        if phase == "pretrain" and step == pre:
            pretrained = snapshot()  # the pre-trained EMA weights, a checkpoint of their own
            version = pretrained.version if pretrained is not None else None
            policy.load_state_dict(ema.averaged.state_dict())  # fine-tune from exactly those
            ema = EMA(policy, power=tc.ema_power, max_value=tc.ema_max_decay)
            optimizer = make_optimizer(policy, tc)
            parents = (dist.broadcast_object(version) if dist.active else version,)
            phase = "finetune"
        phase_step, phase_total = (step, pre) if step < pre else (step - pre, tc.steps)
        for group in optimizer.param_groups:
            group["lr"] = tc.lr * lr_factor(phase_step, tc.lr_warmup_steps, phase_total)
        sampler = samplers["pre" if step < pre else "mix"]
        ids = sampler.sample(tc.batch_size)  # the same global batch on every rank
        batch = next_batch(dataset, ids[lo:hi], policy, device)
        with autocast:
            loss = (
                policy.compute_loss(batch, rows=(lo, hi, tc.batch_size))
                if dist.active
                else policy.compute_loss(batch)
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if dist.active:
            dist.mean_gradients(params)
        optimizer.step()
        if after_step is not None:
            after_step()
        ema.step(policy)
        value = dist.mean(loss.item(), device) if dist.active else loss.item()
        tenth = curve[min(9, step * 10 // total)]
        step += 1
        tenth[0] += value
        tenth[1] += 1
        window_loss += value
        window_n += 1
        for name, part in getattr(policy, "last_terms", {}).items():  # IDQL: actor, v, q
            window_parts[name] = window_parts.get(name, 0.0) + float(part)
        if bar is not None:
            bar.update(1)
        if step % tc.log_every == 0 or step == total:
            now = time.monotonic()
            metrics = {
                **applied,
                "losses/train": window_loss / window_n,
                **{f"losses/{k}": v / window_n for k, v in window_parts.items()},
                "charts/lr": optimizer.param_groups[0]["lr"],
                "charts/ema_decay": ema.decay(ema.optimization_step - 1),
                "charts/step": float(step),
                "timing/samples_per_s": window_n * tc.batch_size / max(now - window_t, 1e-9),
            }
            if bar is not None:
                bar.set_postfix(
                    loss=f"{metrics['losses/train']:.4f}", lr=f"{metrics['charts/lr']:.1e}"
                )
            if log is not None and dist.main:
                log(metrics)
            window_t, window_loss, window_n, window_parts = now, 0.0, 0, {}
        if tc.checkpoint_every and step % tc.checkpoint_every == 0 and step < total:
            checkpoint = snapshot()
    if bar is not None:
        bar.close()
    # the loss curve, so a report can show whether training reached a plateau
    metrics = {
        **metrics,
        **{f"losses/tenth_{i + 1}": sum_ / n for i, (sum_, n) in enumerate(curve) if n},
    }
    if pre:
        metrics = {
            **metrics,
            "train/pretrain_steps": float(pre),
            "train/finetune_steps": float(tc.steps),
        }
    if dist.main and (checkpoint is None or checkpoint.step != step):
        checkpoint = snapshot()
    return TrainResult(checkpoint, metrics, time.monotonic() - t0)


def resume_hash(cfg: ExperimentConfig) -> str:
    """Hash of everything but ``train.steps``: more steps on the same OUT continue the run (the
    cosine schedule then stretches to the new total)."""
    return config_hash(replace(cfg, train=replace(cfg.train, steps=0)))


def with_steps(cfg: ExperimentConfig, steps: int | None) -> ExperimentConfig:
    """``cfg`` with ``train.steps`` overridden (None: unchanged)."""
    return cfg if steps is None else replace(cfg, train=replace(cfg.train, steps=steps))
