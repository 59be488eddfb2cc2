"""ACT's network (policies.act.model): the loss falls, the KL term is used, every decoder layer
counts, padding is masked, inference is the prior's mean. Tiny sizes on CPU."""

from __future__ import annotations

import pytest
import torch

from policies.act.model import ACTModel, ACTModelConfig, act_loss, sinusoid_1d, sinusoid_2d

TINY = ACTModelConfig(
    chunk_size=6,
    dim_model=32,
    n_heads=4,
    dim_feedforward=64,
    n_encoder_layers=2,
    n_decoder_layers=3,
    n_vae_encoder_layers=2,
    latent_dim=8,
    dropout=0.0,
)


def _batch(n: int, seed: int = 0):
    """Chunks that are a function of the state (what a policy can learn)."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(n, 5, generator=g)
    w = torch.linspace(-1, 1, 5 * 3).reshape(5, 3)
    base = torch.tanh(state @ w)  # (n, 3)
    t = torch.linspace(0, 1, TINY.chunk_size)[None, :, None]
    return state, base[:, None] * (1 - t) + 0.5 * t


def test_the_loss_falls_and_predictions_follow_the_state():
    torch.manual_seed(0)
    model = ACTModel(TINY, state_dim=5, action_dim=3)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    state, actions = _batch(256)
    losses = []
    for step in range(50):
        idx = torch.randint(0, 256, (32,), generator=torch.Generator().manual_seed(step))
        pred, dist = model(state[idx], actions=actions[idx])
        loss, parts = act_loss(pred, actions[idx], None, dist, kl_weight=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(parts["l1"])
    assert sum(losses[-10:]) / 10 < 0.35 * sum(losses[:10]) / 10, losses[::10]
    model.eval()
    test_state, test_actions = _batch(64, seed=1)
    with torch.no_grad():
        pred, dist = model(test_state)
    assert dist is None and pred.shape == (64, TINY.chunk_size, 3)
    assert (pred - test_actions).abs().mean() < 0.6 * test_actions.abs().mean()


def test_the_kl_term_is_in_the_loss_and_trains_the_encoder():
    torch.manual_seed(0)
    model = ACTModel(TINY, state_dim=5, action_dim=3)
    state, actions = _batch(16)
    pred, dist = model(state, actions=actions)
    loss, parts = act_loss(pred, actions, None, dist, kl_weight=10.0)
    assert parts["kl"] > 0 and loss.item() == pytest.approx(
        parts["l1"] + 10.0 * parts["kl"], rel=1e-5
    )
    loss.backward()
    assert model.vae_out.weight.grad.abs().sum() > 0  # the CVAE encoder learns
    assert model.vae_action.weight.grad.abs().sum() > 0
    # with the KL weighted, training pulls q(z|s,a) towards the prior
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    kls = []
    for _ in range(30):
        pred, dist = model(state, actions=actions)
        loss, parts = act_loss(pred, actions, None, dist, kl_weight=10.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        kls.append(parts["kl"])
    assert kls[-1] < 0.5 * kls[0]


def test_every_decoder_layer_shapes_the_output():
    """The reference reads its first decoder layer's output only; here the last one's, so every
    layer gets a gradient and changing any one changes the actions."""
    torch.manual_seed(0)
    model = ACTModel(TINY, state_dim=5, action_dim=3).eval()
    state, actions = _batch(4)
    pred, dist = model(state, actions=actions)
    act_loss(pred, actions, None, dist, kl_weight=1.0)[0].backward()
    for i, layer in enumerate(model.decoder):
        assert layer.ffn.lin2.weight.grad.abs().sum() > 0, f"decoder layer {i} gets no gradient"
    with torch.no_grad():  # one channel of each layer's FFN moved: a uniform shift of all
        before = model(state)[0]  # channels would be taken out again by the post-norm
        for i, layer in enumerate(model.decoder):
            layer.ffn.lin2.bias[0] += 1.0
            after = model(state)[0]
            assert (after - before).abs().max() > 1e-3, f"decoder layer {i} does not shape it"
            layer.ffn.lin2.bias[0] -= 1.0


def test_padded_steps_do_not_count():
    torch.manual_seed(0)
    model = ACTModel(TINY, state_dim=5, action_dim=3)
    state, actions = _batch(8)
    pad = torch.zeros(8, TINY.chunk_size, dtype=torch.bool)
    pad[:, 4:] = True  # the episode ended 4 steps into the chunk
    torch.manual_seed(1)
    pred, dist = model(state, actions=actions, pad=pad)
    a = act_loss(pred, actions, pad, dist, 1.0)[1]["l1"]
    changed = actions.clone()
    changed[:, 4:] += 100.0
    torch.manual_seed(1)
    pred, dist = model(state, actions=changed, pad=pad)  # the encoder masks them too
    assert act_loss(pred, changed, pad, dist, 1.0)[1]["l1"] == pytest.approx(a, rel=1e-5)


def test_cameras_become_tokens():
    torch.manual_seed(0)
    cfg = ACTModelConfig(
        chunk_size=4,
        dim_model=32,
        n_heads=4,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=4,
        dropout=0.0,
    )
    model = ACTModel(cfg, state_dim=3, action_dim=2, image_keys=("agentview_image",)).eval()
    images = {"agentview_image": torch.rand(2, 3, 48, 64) * 2 - 1}
    state = torch.randn(2, 3)
    with torch.no_grad():
        pred, _ = model(state, images)
        flipped = {"agentview_image": images["agentview_image"].flip(-1)}
        assert pred.shape == (2, 4, 2) and not torch.allclose(pred, model(state, flipped)[0])


def test_positions_and_config_checks():
    assert sinusoid_1d(10, 16).shape == (10, 16) and sinusoid_2d(3, 4, 16).shape == (12, 16)
    assert not torch.allclose(sinusoid_2d(3, 4, 16)[0], sinusoid_2d(3, 4, 16)[1])
    with pytest.raises(ValueError, match="divisible"):
        ACTModelConfig(dim_model=30, n_heads=4)
    with pytest.raises(ValueError, match="needs a low-dim state or"):
        ACTModel(TINY, state_dim=0, action_dim=3)
