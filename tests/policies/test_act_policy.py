"""ACT as a policy class: ``[policy] algorithm = "act"`` through the learner's training loop,
the checkpoint format (header, sidecar, sha256, spec) and the actors' runtime — the same path
Diffusion Policy takes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bus.config import ConfigError
from episodes.synthetic import synthetic_episode
from learner.dataset import WindowDataset
from learner.train import load_experiment, train
from policies.act.policy import ACTConfig, ACTPolicy
from policies.checkpoint import load_checkpoint
from policies.runtime import DiffusionRuntime

TOML = {
    "policy": {
        "algorithm": "act",
        "name": "act-tiny",
        "obs_keys": ["robot0_eef_pos", "robot0_eef_quat"],
        "horizon": 6,
        "n_action_steps": 3,
        "dim_model": 32,
        "n_heads": 4,
        "dim_feedforward": 64,
        "n_encoder_layers": 1,
        "n_decoder_layers": 2,
        "n_vae_encoder_layers": 1,
        "latent_dim": 8,
        "kl_weight": 5.0,
    },
    "train": {"steps": 4, "batch_size": 8, "lr_warmup_steps": 1, "log_every": 2, "num_threads": 1},
}


def test_act_trains_checkpoints_loads_and_acts(tmp_path):
    cfg = load_experiment(TOML)
    assert isinstance(cfg.policy, ACTConfig) and cfg.policy.kl_weight == 5.0
    eps = [synthetic_episode(f"e{i}", 20, seed=i, source="human") for i in range(3)]
    p = cfg.policy
    dataset = WindowDataset(eps, p.input_keys, p.horizon, p.n_obs_steps, p.n_action_steps)
    result = train(cfg, dataset, tmp_path / "run", progress=False)
    meta = result.checkpoint
    assert meta.algorithm == "act" and meta.spec.algorithm == "act" and meta.step == 4
    assert meta.spec.n_obs_steps == 1 and meta.spec.horizon == 6
    sidecar = json.loads((tmp_path / "run" / "checkpoints" / f"{meta.version}.json").read_text())
    assert sidecar["algorithm"] == "act" and sidecar["config"]["policy"]["kl_weight"] == 5.0
    assert sidecar["config"]["policy"]["algorithm"] == "act"
    policy, loaded = load_checkpoint(
        tmp_path / "run" / "checkpoints" / f"{meta.version}.safetensors"
    )
    assert isinstance(policy, ACTPolicy) and loaded.version == meta.version
    assert len(policy.model.decoder) == 2
    runtime = DiffusionRuntime.from_path(
        tmp_path / "run" / "checkpoints" / f"{meta.version}.safetensors"
    )
    runtime.check_cell(
        {
            "robot0_eef_pos": ((3,), "float64"),
            "robot0_eef_quat": ((4,), "float32"),
            "robot0_gripper_qpos": ((2,), "float64"),
        },
        7,
    )
    obs = {k: np.asarray(v[0]) for k, v in eps[0].steps.obs.items()}
    a = runtime.predict_action([obs])
    assert a.shape == (3, 7) and a.dtype == np.float32 and np.isfinite(a).all()
    runtime.reseed(123)  # deterministic: the latent is the prior's mean
    np.testing.assert_array_equal(runtime.predict_action([obs]), a)


def test_loss_is_l1_plus_weighted_kl():
    cfg = load_experiment(TOML).policy
    eps = [synthetic_episode("e0", 20, seed=0, source="human")]
    dataset = WindowDataset(eps, cfg.input_keys, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
    policy = ACTPolicy(cfg, dataset.spec(algorithm="act"))
    stats = dataset.stats_data()
    policy.normalizer.fit({k: stats[k] for k in policy.normalized_keys}, {})
    batch = dataset.batch(np.arange(4))
    b = {
        "obs": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch["obs"].items()},
        "action": torch.from_numpy(batch["action"]),
    }
    torch.manual_seed(0)
    with_kl = policy.compute_loss(b)
    object.__setattr__(policy.config, "kl_weight", 0.0)
    torch.manual_seed(0)
    assert policy.compute_loss(b) < with_kl  # the same latent sample: only the KL term differs


@pytest.mark.parametrize(
    "table, match",
    [
        ({"algorithm": "transformer"}, "unknown policy algorithm 'transformer'"),
        ({"algorithm": "act", "down_dims": [16, 32]}, "unknown config key policy.'down_dims'"),
        ({"algorithm": "act", "n_heads": 5}, "not divisible by n_heads"),
        ({"algorithm": "act", "n_action_steps": 20}, "n_action_steps must lie in"),
    ],
)
def test_bad_policy_tables_are_clear_errors(table, match):
    with pytest.raises(ConfigError, match=match):
        load_experiment({"policy": table})


def test_diffusion_stays_the_default():
    from policies.diffusion import DiffusionConfig

    assert isinstance(load_experiment({}).policy, DiffusionConfig)
    assert isinstance(
        load_experiment({"policy": {"algorithm": "diffusion"}}).policy, DiffusionConfig
    )


def test_act_refuses_diffusion_sampler_settings():
    cfg = ACTConfig(
        obs_keys=("robot0_eef_pos",),
        horizon=4,
        n_action_steps=2,
        dim_model=16,
        n_heads=2,
        dim_feedforward=32,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=4,
    )
    from bus.messages import PolicySpec, TensorSpec

    policy = ACTPolicy(
        cfg,
        PolicySpec(
            obs={"robot0_eef_pos": TensorSpec((3,), "float64")},
            action_dim=2,
            n_obs_steps=1,
            horizon=4,
            n_action_steps=2,
            algorithm="act",
        ),
    )
    policy.normalizer.fit(
        {"robot0_eef_pos": np.random.rand(10, 3), "action": np.random.rand(10, 2)}, {}
    )
    with pytest.raises(ValueError, match="no sampler"):
        policy.predict_action({"robot0_eef_pos": torch.zeros(1, 1, 3)}, sampler="ddim")


def test_temporal_ensembling_weights_every_chunks_action_for_this_step():
    from policies.act.policy import TemporalEnsembler

    ens = TemporalEnsembler(coeff=0.5, chunk=3)
    c = [torch.full((1, 3, 2), 10.0 * (i + 1)) + torch.arange(3.0)[None, :, None] for i in range(4)]
    np.testing.assert_allclose(ens.update(c[0]), [[[10.0, 10.0]]])  # alone: its first action
    w = np.exp(-0.5 * np.arange(2))  # oldest first: chunk 0's action 1, chunk 1's action 0
    np.testing.assert_allclose(ens.update(c[1])[0, 0, 0], (w @ [11.0, 20.0]) / w.sum(), rtol=1e-6)
    w = np.exp(-0.5 * np.arange(3))
    np.testing.assert_allclose(
        ens.update(c[2])[0, 0, 0], (w @ [12.0, 21.0, 30.0]) / w.sum(), rtol=1e-6
    )
    # chunk 0 has no action left for step 3: chunks 1..3 remain
    np.testing.assert_allclose(
        ens.update(c[3])[0, 0, 0], (w @ [22.0, 31.0, 40.0]) / w.sum(), rtol=1e-6
    )
    ens.reset()
    np.testing.assert_allclose(ens.update(c[3]), [[[40.0, 40.0]]])


def test_temporal_ensembling_in_the_runtime_forgets_each_episode(tmp_path):
    toml = {**TOML, "policy": {**TOML["policy"], "n_action_steps": 1, "temporal_ensemble": True}}
    cfg = load_experiment(toml)
    eps = [synthetic_episode(f"e{i}", 20, seed=i, source="human") for i in range(2)]
    p = cfg.policy
    dataset = WindowDataset(eps, p.input_keys, p.horizon, p.n_obs_steps, p.n_action_steps)
    meta = train(cfg, dataset, tmp_path / "run", progress=False).checkpoint
    runtime = DiffusionRuntime.from_path(
        tmp_path / "run" / "checkpoints" / f"{meta.version}.safetensors"
    )
    obs = [{k: np.asarray(v[i]) for k, v in eps[0].steps.obs.items()} for i in range(3)]
    first = [runtime.predict_action([o]) for o in obs]
    assert all(a.shape == (1, 7) for a in first) and len(runtime.policy.ensembler.preds) == 3
    runtime.reset(seed=1)  # a new episode: the same steps give the same actions again
    assert runtime.policy.ensembler.preds == []
    for o, a in zip(obs, first):
        np.testing.assert_allclose(runtime.predict_action([o]), a, rtol=1e-5, atol=1e-6)
    own = runtime.policy.ensembler.preds[-1][0, 0].numpy()  # step 2's chunk alone would say
    assert np.abs(own - first[2][0]).max() > 1e-4  # ... not what the ensemble executes
    with pytest.raises(ValueError, match="n_action_steps = 1"):
        ACTConfig(n_action_steps=2, temporal_ensemble=True)
    with pytest.raises(ValueError, match="temporal_ensemble_coeff"):
        ACTConfig(temporal_ensemble_coeff=-1.0)
