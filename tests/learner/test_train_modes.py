"""Training modes on synthetic episodes with a tiny model: finetune and pretrain_finetune."""

import json
from dataclasses import replace

import numpy as np
import pytest

from bus.errors import ConfigError
from episodes.synthetic import synthetic_episode
from learner.dataset import DataConfig, WindowDataset
from learner.train import ExperimentConfig, TrainConfig, lr_factor, train
from policies.diffusion import DiffusionConfig

POLICY = DiffusionConfig(
    name="tiny",
    obs_keys=("robot0_eef_pos", "robot0_eef_quat"),
    down_dims=(16, 32),
    diffusion_step_embed_dim=16,
    sampler="ddim",
    num_inference_steps=2,
)


def dataset(sources: tuple[str, ...]) -> WindowDataset:
    eps = [synthetic_episode(f"e{i}", 20, seed=i, source=s) for i, s in enumerate(sources)]
    return WindowDataset(eps, POLICY.obs_keys)


def cfg(**train_kw) -> ExperimentConfig:
    tc = TrainConfig(
        steps=3, batch_size=8, lr_warmup_steps=1, log_every=1, num_threads=1, **train_kw
    )
    return ExperimentConfig(
        POLICY, tc, DataConfig(mixture="weighted", weights={"human": 0.5, "autonomous": 0.5})
    )


def test_finetune_records_its_parent(tmp_path):
    data = dataset(("human", "autonomous"))
    parent = train(cfg(), data, tmp_path / "a", progress=False).checkpoint
    path = tmp_path / "a" / "checkpoints" / f"{parent.version}.safetensors"
    child = train(
        cfg(mode="finetune", init_checkpoint=str(path)), data, tmp_path / "b", progress=False
    ).checkpoint
    assert child.parents == (parent.version,) and child.step == 3


def test_pretrain_then_finetune(tmp_path):
    seen = []
    result = train(
        cfg(mode="pretrain_finetune", pretrain_steps=2),
        dataset(("human", "autonomous")),
        tmp_path,
        progress=False,
        log=lambda m: seen.append(m["charts/lr"]),
    )
    assert result.checkpoint.step == 5
    assert seen[2] == pytest.approx(0.0)  # warm-up restarts at the switch: step 0 of phase 2
    # the pre-trained weights are a checkpoint of their own, and the fine-tune's parent
    (parent,) = result.checkpoint.parents
    pre = json.loads((tmp_path / "checkpoints" / f"{parent}.json").read_text())
    assert pre["step"] == 2 and pre["parents"] == []
    final = json.loads((tmp_path / "checkpoints" / f"{result.checkpoint.version}.json").read_text())
    assert final["config"]["train"]["mode"] == "pretrain_finetune"
    assert (
        final["metrics"]["train/pretrain_steps"] == 2
        and final["metrics"]["train/finetune_steps"] == 3
    )
    with pytest.raises(ConfigError, match="pretrain_steps"):
        train(
            cfg(mode="pretrain_finetune"),
            dataset(("human", "autonomous")),
            tmp_path / "y",
            progress=False,
        )
    with pytest.raises(ValueError, match="autonomous"):
        train(
            cfg(mode="pretrain_finetune", pretrain_steps=2),
            dataset(("human",)),
            tmp_path / "x",
            progress=False,
        )


def test_pretraining_samples_autonomous_windows_only(tmp_path, monkeypatch):
    """Issue 40: the pre-training phase's batches hold autonomous windows alone, the fine-tune's
    the mixture — checked on the window ids train() actually drew, not only on the phase
    switch (a pre-training on all windows passed the test above)."""
    from learner.sampler import MixtureSampler

    drawn: list[np.ndarray] = []
    real = MixtureSampler.sample

    def record(self, batch_size):
        ids = real(self, batch_size)
        drawn.append(np.array(ids))
        return ids

    monkeypatch.setattr(MixtureSampler, "sample", record)
    data = dataset(("human", "autonomous", "human", "autonomous"))
    train(cfg(mode="pretrain_finetune", pretrain_steps=4), data, tmp_path, progress=False)
    assert len(drawn) == 4 + 3
    src = data.window_source
    assert all(set(src[ids].tolist()) == {"autonomous"} for ids in drawn[:4]), [
        set(src[ids].tolist()) for ids in drawn[:4]
    ]
    assert "human" in set(np.concatenate([src[ids] for ids in drawn[4:]]).tolist())


def test_lr_schedule():
    assert lr_factor(0, 10, 100) == 0 and lr_factor(10, 10, 100) == 1
    assert lr_factor(55, 10, 100) == pytest.approx(0.5) and lr_factor(
        100, 10, 100
    ) == pytest.approx(0)


def test_resume_refuses_another_config(tmp_path):
    data = dataset(("human", "autonomous"))
    train(cfg(), data, tmp_path, progress=False)
    with pytest.raises(ConfigError):
        train(replace(cfg(), train=replace(cfg().train, lr=1.0)), data, tmp_path, progress=False)


def test_weighted_mixture_with_an_empty_source_is_an_error(tmp_path):
    with pytest.raises(
        ValueError,
        match=r"source 'autonomous' \(weight 0.5\) has no episodes.*"
        r"data.sources = \['human', 'autonomous'\]",
    ):
        train(cfg(), dataset(("human", "human")), tmp_path, progress=False)
    from learner.sampler import MixtureSampler

    with pytest.raises(ValueError, match="source 'autonomous'"):
        MixtureSampler(np.array(["human"] * 4), weights={"human": 0.5, "autonomous": 0.5})
    # weight 0 says "not this source": no error, and never drawn
    ok = MixtureSampler(np.array(["human"] * 4), weights={"human": 1.0, "autonomous": 0.0})
    assert set(ok.sample(16).tolist()) <= {0, 1, 2, 3}
