"""Every knob the learner reads is echoed into the checkpoint's sidecar, and changing it changes
what training (or the trained policy) does — no setting is silently ignored.

One baseline training of a tiny model (3 steps) on synthetic episodes, then one training per
knob with only that knob changed. Each case names what must differ from the baseline: the
weights, the parameter shapes, the predicted actions of the loaded checkpoint (seeded noise), the
number of checkpoints or metric records, or a metric that says what was applied.
"""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from episodes.synthetic import synthetic_episode
from learner.dataset import DataConfig, WindowDataset, select_episodes
from learner.train import ExperimentConfig, TrainConfig, train
from policies.checkpoint import load_checkpoint
from policies.diffusion import DiffusionConfig

POLICY = DiffusionConfig(
    name="tiny",
    obs_keys=("robot0_eef_pos", "robot0_eef_quat"),
    down_dims=(16, 32),
    diffusion_step_embed_dim=16,
    n_groups=8,
    sampler="ddim",
    num_inference_steps=2,
)
TRAIN = TrainConfig(steps=3, batch_size=8, lr_warmup_steps=1, log_every=1, num_threads=1)
DATA = DataConfig()
# 3 human, 3 autonomous of which seed 4 failed (synthetic episodes succeed on odd seeds)
EPISODES = [
    synthetic_episode(f"e{i}", 24, seed=i, source="human" if i < 3 else "autonomous")
    for i in range(6)
]

# (table, key, new value, what must differ from the baseline)
CASES = [
    ("train", "steps", 4, "weights"),
    ("train", "batch_size", 4, "weights"),
    ("train", "lr", 1e-2, "weights"),
    ("train", "betas", (0.5, 0.9), "weights"),
    ("train", "weight_decay", 0.5, "weights"),
    ("train", "lr_warmup_steps", 3, "weights"),
    ("train", "ema_power", 0.3, "weights"),
    ("train", "ema_max_decay", 0.1, "weights"),
    ("train", "seed", 7, "weights"),
    ("train", "bf16", True, "metric:train/bf16"),
    ("train", "num_threads", 2, "metric:train/threads"),
    ("train", "checkpoint_every", 1, "checkpoints"),
    ("train", "log_every", 2, "logs"),
    ("policy", "obs_keys", ("robot0_eef_pos",), "shapes"),
    ("policy", "n_obs_steps", 1, "shapes"),
    ("policy", "horizon", 12, "actions"),
    ("policy", "n_action_steps", 4, "actions"),
    ("policy", "down_dims", (16, 24), "shapes"),
    ("policy", "diffusion_step_embed_dim", 8, "shapes"),
    ("policy", "kernel_size", 3, "shapes"),
    ("policy", "n_groups", 4, "weights"),
    ("policy", "cond_predict_scale", False, "shapes"),
    ("policy", "num_train_timesteps", 50, "weights"),
    ("policy", "beta_schedule", "linear", "weights"),
    ("policy", "clip_sample", False, "actions"),
    ("policy", "sampler", "ddpm", "actions"),
    ("policy", "num_inference_steps", 4, "actions"),
    ("policy", "normalization", {"robot0_eef_pos": "max_abs", "action": "identity"}, "weights"),
    ("policy", "action_rotation", "rotation_6d", "shapes"),
    ("data", "sources", ("human",), "weights"),
    ("data", "autonomous_filter", "all", "weights"),
    ("data", "mixture", "weighted", "weights"),
    ("data", "max_episodes", 1, "weights"),
    ("data", "tasks", ("Other",), "no-data"),
]
# Read elsewhere, with tests of their own: train.mode / init_checkpoint / pretrain_steps
# (test_train_modes.py), data.weights (with mixture = weighted, test_train_modes.py and
# test_dataset_sampler.py), train.compile (torch.compile, below, long), train.device (one device
# here). The image-encoder knobs (cameras, crop_hw, image_feature_dim, num_keypoints) need
# camera episodes: tests/policies/test_diffusion_policy.py.
NOT_HERE = {
    ("train", "mode"),
    ("train", "init_checkpoint"),
    ("train", "pretrain_steps"),
    ("train", "compile"),
    ("train", "device"),
    ("data", "weights"),
    ("policy", "name"),
    ("policy", "cameras"),
    ("policy", "crop_hw"),
    ("policy", "image_feature_dim"),
    ("policy", "num_keypoints"),
}


def configure(table: str | None = None, key: str = "", value: object = None) -> ExperimentConfig:
    cfg = ExperimentConfig(POLICY, TRAIN, DATA)
    if table is None:
        return cfg
    if (table, key) == ("data", "mixture"):  # weighted needs its weights
        return replace(
            cfg, data=replace(DATA, mixture="weighted", weights={"human": 0.9, "autonomous": 0.1})
        )
    return replace(cfg, **{table: replace(getattr(cfg, table), **{key: value})})


def run(cfg: ExperimentConfig, out: Path) -> dict:
    """Train on the episodes ``cfg.data`` selects; what a case may look at."""
    chosen = select_episodes(EPISODES, cfg.data)
    if not chosen:
        return {"no-data": True}
    logs: list[dict] = []
    result = train(
        cfg, WindowDataset(chosen, cfg.policy.obs_keys), out, progress=False, log=logs.append
    )
    stem = out / "checkpoints" / result.checkpoint.version
    policy, meta = load_checkpoint(stem.with_suffix(".safetensors"))
    to = policy.config.n_obs_steps
    obs = {
        k: torch.from_numpy(np.asarray(EPISODES[0].steps.obs[k][:to], np.float32))[None]
        for k in policy.config.obs_keys
    }
    actions = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    return {
        "sidecar": json.loads(stem.with_suffix(".json").read_text()),
        "weights": load_file(stem.with_suffix(".safetensors")),
        "actions": actions,
        "checkpoints": len(list((out / "checkpoints").glob("*.json"))),
        "logs": len(logs),
        "metrics": result.checkpoint.metrics,
    }


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    return run(configure(), tmp_path_factory.mktemp("baseline"))


def test_every_knob_is_covered():
    """A new knob must get a case here (or a reason in NOT_HERE)."""
    known = {
        (t, f.name)
        for t, cls in (("train", TrainConfig), ("policy", DiffusionConfig), ("data", DataConfig))
        for f in fields(cls)
    }
    covered = {(t, k) for t, k, _, _ in CASES} | NOT_HERE
    assert known - covered == set(), "knobs without a test case"
    assert covered - known == set(), "cases for knobs that no longer exist"


def test_baseline_records_what_it_applied(baseline):
    assert baseline["metrics"]["train/bf16"] == 0.0  # "auto" on a CPU: fp32
    assert baseline["metrics"]["train/compiled"] == 0.0
    assert baseline["metrics"]["train/threads"] == 1.0


def _differs(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() != b.keys() or any(_differs(a[k], b[k]) for k in a)
    return a.shape != b.shape or not torch.equal(a, b)


@pytest.mark.parametrize(
    ("table", "key", "value", "effect"), CASES, ids=[f"{t}.{k}" for t, k, _, _ in CASES]
)
def test_knob_is_echoed_and_changes_training(baseline, tmp_path, table, key, value, effect):
    got = run(configure(table, key, value), tmp_path)
    if effect == "no-data":  # every episode filtered out: nothing to train on
        assert got == {"no-data": True}
        return
    echoed = got["sidecar"]["config"][table][key]
    want = value if (table, key) != ("data", "mixture") else "weighted"
    assert echoed == (list(want) if isinstance(want, tuple) else want)
    base_echo = baseline["sidecar"]["config"][table][key]
    assert base_echo != echoed, "the case must change the knob"
    if effect == "shapes":
        shapes = {k: tuple(v.shape) for k, v in got["weights"].items()}
        assert shapes != {k: tuple(v.shape) for k, v in baseline["weights"].items()}
    elif effect.startswith("metric:"):
        name = effect.split(":", 1)[1]
        assert got["metrics"][name] != baseline["metrics"][name]
    elif effect in ("checkpoints", "logs"):
        assert got[effect] != baseline[effect]
    else:
        assert _differs(got[effect], baseline[effect]), (
            f"{table}.{key} = {value!r} changed no {effect}"
        )


@pytest.mark.long  # torch.compile's first compile of the U-Net: tens of CPU-s
def test_compile_true_compiles_on_cpu(baseline, tmp_path, monkeypatch):
    import tqdm

    monkeypatch.setattr(tqdm.tqdm, "monitor_interval", 0)  # inductor's progress bars: no thread
    try:
        got = run(configure("train", "compile", True), tmp_path)
    finally:  # inductor's compile workers (a learner keeps them for its life; a test must not)
        from torch._inductor import async_compile as ac

        ac.shutdown_compile_workers()
        if ac.AsyncCompile.pool.cache_info().currsize:
            ac.AsyncCompile.pool().shutdown(wait=True)
            ac.AsyncCompile.pool.cache_clear()
    assert (
        got["metrics"]["train/compiled"] == 1.0
        and got["sidecar"]["config"]["train"]["compile"] is True
    )
