"""Diffusion Policy on tiny CPU models: shapes, learning, samplers, normaliser, encoders."""

import numpy as np
import pytest
import torch

from bus.messages import PolicySpec, TensorSpec
from policies.diffusion import DiffusionConfig, DiffusionPolicy
from policies.diffusion.ema import EMA
from policies.diffusion.normalizer import LinearNormalizer, MissingStats, fit_limits
from policies.diffusion.scheduler import NoiseScheduler, make_betas
from policies.diffusion.vision import ImageEncoder, crop
from tests.policies.tiny import CONFIG, SPEC, obs_batch, tiny_policy


def test_predict_action_shapes():
    policy = tiny_policy().eval()
    out = policy.predict_action(obs_batch(3), torch.Generator().manual_seed(0))
    assert out.shape == (3, CONFIG.n_action_steps, SPEC.action_dim)  # B,To,Do -> B,Ta,Da
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("sampler,steps", [("ddim", 10), ("ddpm", 100), ("ddpm", 10), ("ddim", 1)])
def test_samplers_run_and_are_seeded(sampler, steps):
    policy = tiny_policy().eval()
    obs = obs_batch(2)
    a = policy.predict_action(obs, torch.Generator().manual_seed(1), sampler, steps)
    b = policy.predict_action(obs, torch.Generator().manual_seed(1), sampler, steps)
    assert torch.equal(a, b) and a.shape == (2, 8, 7)
    lo, hi = policy.normalizer.stats("action")["min"], policy.normalizer.stats("action")["max"]
    assert (a >= lo - 1e-4).all() and (a <= hi + 1e-4).all()  # clip_sample keeps x0 in range


def test_loss_decreases_on_a_toy_batch():
    policy = tiny_policy()
    g = torch.Generator().manual_seed(0)
    ramp = torch.linspace(-1, 1, 16)[None, :, None] * torch.rand((16, 1, 7), generator=g)
    batch = {"obs": obs_batch(16), "action": ramp}
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):  # the same noise and steps every time: the loss must fall fast
        loss = policy.compute_loss(batch, torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])


def test_scheduler_matches_cosine_schedule():
    betas = make_betas(100)
    acp = torch.cumprod(1 - betas, 0)
    f = lambda t: np.cos((t / 100 + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    assert np.allclose(acp[:99].numpy(), [f(t + 1) / f(0) for t in range(99)], atol=1e-6)
    s = NoiseScheduler(100)
    assert s.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    x0, eps = torch.rand(4, 16, 7) * 2 - 1, torch.randn(4, 16, 7)
    t = torch.tensor([0, 10, 50, 90])
    xt = s.add_noise(x0, eps, t)
    for i, ti in enumerate(t.tolist()):  # the exact noise recovers x0 from any step
        assert torch.allclose(s._x0(eps[i : i + 1], ti, xt[i : i + 1]), x0[i : i + 1], atol=1e-3)


def test_normaliser_round_trip_and_limits():
    rng = np.random.default_rng(0)
    data = rng.normal(3, 5, size=(200, 4)).astype(np.float32)
    data[:, 2] = 7.0  # a constant dimension is shifted, not scaled
    n = LinearNormalizer()
    n.fit({"x": data})
    x = torch.from_numpy(data)
    y = n.normalize("x", x)
    assert torch.allclose(y[:, [0, 1, 3]].min(0).values, torch.tensor(-1.0), atol=1e-6)
    assert torch.allclose(y[:, [0, 1, 3]].max(0).values, torch.tensor(1.0), atol=1e-6)
    assert torch.allclose(y[:, 2], torch.tensor(0.0))
    assert torch.allclose(n.unnormalize("x", y), x, atol=1e-5)
    assert fit_limits(data)["scale"].shape == (4,)
    with pytest.raises(MissingStats):
        n.normalize("y", x)


def test_ema_warmup_and_average():
    lin = torch.nn.Linear(2, 1)
    ema = EMA(lin, power=0.75, max_value=0.9999)
    assert ema.decay(0) == 0.0 and ema.decay(1) == 0.0
    assert ema.decay(11) == pytest.approx(1 - 11**-0.75)
    assert ema.decay(10**9) == 0.9999
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema.step(lin)  # decay 0: copies
    assert torch.equal(ema.averaged.weight, lin.weight)


def test_image_encoder_and_crop():
    enc = ImageEncoder(crop_hw=(76, 76))
    x = torch.rand(2, 3, 84, 84) * 2 - 1
    assert enc(x).shape == (2, 64)
    enc.eval()
    assert torch.equal(crop(x, (76, 76), random=False), x[:, :, 4:80, 4:80])
    # GroupNorm instead of BatchNorm, everywhere
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in enc.modules())
    crops = crop(x, (76, 76), torch.Generator().manual_seed(0))
    assert crops.shape == (2, 3, 76, 76)


def test_image_policy_shapes():
    spec = PolicySpec(
        obs={
            "agentview_image": TensorSpec((84, 84, 3), "uint8"),
            "robot0_eef_pos": TensorSpec((3,), "float32"),
        },
        action_dim=7,
    )
    cfg = DiffusionConfig(
        obs_keys=("robot0_eef_pos",),
        cameras=("agentview",),
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        num_inference_steps=2,
        sampler="ddim",
    )
    policy = DiffusionPolicy(cfg, spec)
    policy.normalizer.fit(
        {"robot0_eef_pos": np.random.randn(10, 3), "action": np.random.randn(10, 7)}
    )
    assert policy.model.diffusion_step_encoder[1].in_features == 16
    obs = {
        "agentview_image": torch.randint(0, 256, (2, 2, 84, 84, 3), dtype=torch.uint8),
        "robot0_eef_pos": torch.randn(2, 2, 3),
    }
    loss = policy.compute_loss({"obs": obs, "action": torch.rand(2, 16, 7)})
    loss.backward()
    assert policy.obs_encoder.output_dim == 64 + 3
    assert policy.eval().predict_action(obs).shape == (2, 8, 7)
