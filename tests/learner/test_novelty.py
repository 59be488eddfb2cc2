"""Novelty reweighting (learner.novelty): a trained ensemble disagrees off its data, the weights
follow exp(novelty / beta) within the autonomous source, and ``autoil train --novelty-ensemble``
trains with them."""

from __future__ import annotations

import json
import pickle
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from autoil import cli
from bus.errors import ConfigError
from episodes.format import write_episode
from episodes.synthetic import synthetic_episode
from learner.dataset import WindowDataset
from learner.novelty import (
    NoveltyConfig,
    WindowWeights,
    effective_sample_size,
    novelty_weights,
    score_windows,
)
from learner.sampler import MixtureSampler
from learner.train import load_experiment, train
from policies.checkpoint import load_checkpoint

KEYS = ["robot0_eef_pos"]
POLICY = """
obs_keys = ["robot0_eef_pos"]
n_obs_steps = 2
horizon = 8
n_action_steps = 4
down_dims = [16, 32]
diffusion_step_embed_dim = 16
num_train_timesteps = 20
sampler = "ddim"
num_inference_steps = 4
"""
"""A tiny low-dim Diffusion Policy on ``_episode``'s data (also
tests/learner/test_distributed.py)."""
CONFIG = f"""
[policy]
name = "nov"
{POLICY}
[train]
steps = 200
batch_size = 32
lr = 3e-3
lr_warmup_steps = 5
log_every = 1000
num_threads = 1
[data]
mixture = "aggregate"
[novelty]
members = 3
beta = 0.05
samples = 8
"""


def _episode(i: int, source: str, centre: float, n: int = 30):
    """A smooth path near ``centre`` in each coordinate; the action is a fixed function of it."""
    t = np.linspace(0, 1, n)[:, None]
    pos = centre + 0.5 * np.sin(2 * np.pi * (t + i / 7) * np.array([[1.0, 1.3, 0.7]]))
    action = np.concatenate([np.tanh(pos), np.cos(pos)[:, :1]], 1).astype(np.float32)
    ep = synthetic_episode(f"{source}-{i}", n, seed=i, source=source, action_dim=4)
    return replace(
        ep,
        meta=replace(ep.meta, env_success=True),  # kept: it passed F
        steps=replace(ep.steps, actions=action, obs=dict(ep.steps.obs, robot0_eef_pos=pos)),
    )


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    """Three policies trained on the same human episodes (centre 0) with seeds 0, 1, 2."""
    data = tomllib.loads(CONFIG)
    human = [_episode(i, "human", 0.0) for i in range(6)]
    ds = WindowDataset(human, KEYS, 8, 2, 4)
    members, paths = [], []
    for seed in range(3):
        cfg = load_experiment(data)
        cfg = replace(cfg, train=replace(cfg.train, seed=seed))
        out = tmp_path_factory.mktemp(f"member{seed}")
        res = train(cfg, ds, out, progress=False)
        path = out / "checkpoints" / f"{res.checkpoint.version}.safetensors"
        members.append(load_checkpoint(path)[0])
        paths.append(path)
    return members, paths, human


@pytest.mark.parametrize("kind", ["action", "embedding"])
def test_an_ensemble_disagrees_more_off_its_training_states(ensemble, kind):
    members, _, _ = ensemble
    near = [_episode(10 + i, "autonomous", 0.0) for i in range(3)]  # where the data was
    far = [_episode(20 + i, "autonomous", 3.0) for i in range(3)]  # never seen
    ds = WindowDataset(near + far, KEYS, 8, 2, 4)
    ids = np.arange(len(ds))
    cfg = NoveltyConfig(kind=kind, samples=8)
    scores = score_windows(members, ds, ids, cfg)
    is_far = ds.window_episode >= len(near)
    assert scores.shape == (len(ds),) and np.all(np.isfinite(scores))
    # every off-data window scores above the median in-data one, and far more on average.
    # Measured (200 steps, 8 samples): action 0.129 against 0.049, embedding 83 against 3.9;
    # with 2 denoising samples per member the sampling noise alone scored 0.17 in-data.
    far, near_mean = scores[is_far].mean(), scores[~is_far].mean()
    assert np.min(scores[is_far]) > np.median(scores[~is_far])
    assert far > (2 if kind == "action" else 5) * near_mean, (kind, far, near_mean)
    again = score_windows(members, ds, ids, cfg)
    np.testing.assert_array_equal(scores, again)  # seeded: a function of weights and data


def test_weights_follow_exp_novelty_within_the_autonomous_source():
    eps = [
        _episode(0, "human", 0.0),
        _episode(1, "autonomous", 0.0),
        _episode(2, "autonomous", 3.0),
    ]
    ds = WindowDataset(eps, KEYS, 8, 2, 4)
    auto = np.flatnonzero(ds.window_source == "autonomous")
    scores = np.linspace(0.0, 1.0, len(auto))
    w = novelty_weights(ds, scores, beta=0.25)
    assert np.all(w[ds.window_source == "human"] == 1.0)
    assert w[auto].mean() == pytest.approx(1.0)
    np.testing.assert_allclose(w[auto][1:] / w[auto][:-1], np.exp(np.diff(scores) / 0.25))
    flat = novelty_weights(ds, scores, beta=1e6)  # large beta: uniform again
    np.testing.assert_allclose(flat[auto], 1.0, rtol=1e-5)
    assert effective_sample_size(flat[auto]) == pytest.approx(len(auto), rel=1e-5)
    assert effective_sample_size(w[auto]) < 0.9 * len(auto)
    # with the study's 50-50 mixture the autonomous half is drawn by weight, the human half not
    # what the learner hands the sampler: picklable, since torchrun's ranks get it in a broadcast
    weight = pickle.loads(pickle.dumps(WindowWeights(w)))
    s = MixtureSampler(
        ds.window_source, weights={"human": 0.5, "autonomous": 0.5}, sample_weight=weight, seed=0
    )
    drawn = s.sample(20000)
    assert abs(np.mean(ds.window_source[drawn] == "human") - 0.5) < 0.02
    top = auto[-len(auto) // 4 :]
    assert np.isin(drawn, top).mean() > 2 * 0.5 * len(top) / len(auto)  # the novel quarter gains
    with pytest.raises(ValueError, match="scores for"):
        novelty_weights(ds, scores[:-1], beta=1.0)


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"kind": "surprise"}, "novelty.kind"),
        ({"members": 1}, "at least 2"),
        ({"beta": 0.0}, "novelty.beta"),
        ({"samples": 0}, "must be >= 1"),
    ],
)
def test_bad_novelty_settings_are_clear_errors(table, match):
    with pytest.raises(ConfigError, match=match):
        NoveltyConfig(**table)


def test_train_cli_weights_by_the_ensemble(ensemble, tmp_path, capsys):
    _, paths, human = ensemble
    root = tmp_path / "eps"
    for ep in human + [_episode(30, "autonomous", 0.0), _episode(31, "autonomous", 3.0)]:
        write_episode(root / f"{ep.meta.episode_id}.mcap", ep)
    config = tmp_path / "nov.toml"
    config.write_text(CONFIG)
    args = ["train", "--root", str(root), "--config", str(config), "--steps", "5", "--no-progress"]
    assert (
        cli.main([*args, "--out", str(tmp_path / "a"), "--novelty-ensemble", *map(str, paths)]) == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    m = out["metrics"]
    assert m["novelty/windows"] > 0 and 0 < m["novelty/ess_fraction"] < 0.9, m
    saved = np.load(tmp_path / "a" / "novelty.npz")
    far = saved["episode_id"] == "autonomous-31"
    assert saved["novelty"][far].min() > saved["novelty"][~far].max()
    assert saved["weight"][far].mean() > saved["weight"][~far].mean()
    assert str(saved["kind"]) == "action" and float(saved["beta"]) == 0.05
    # the config says 3 members: two checkpoints are refused, in words
    assert (
        cli.main([*args, "--out", str(tmp_path / "b"), "--novelty-ensemble", *map(str, paths[:2])])
        == 2
    )
    assert "members = 3" in capsys.readouterr().err
