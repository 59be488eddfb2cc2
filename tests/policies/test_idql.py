"""IDQL as a policy class (``[policy] algorithm = "idql"``): the critic ranks chunks by success,
the chosen-action path through the learner's loop, checkpoints and runtime, the target
networks, and config errors. Hand-built low-dim episodes, tiny networks, CPU."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from autoil.commands.eval_cmd import parse_overrides
from bus.config import ConfigError
from bus.messages import EpisodeMeta, StepBlock
from episodes.format import Episode
from learner.dataset import WindowDataset
from learner.train import (
    TrainConfig,
    load_experiment,
    make_optimizer,
    next_batch,
    to_torch,
    train,
    with_steps,
)
from policies.algorithms import algorithm_of, set_inference
from policies.checkpoint import load_checkpoint
from policies.diffusion import DiffusionConfig, DiffusionPolicy
from policies.diffusion.ema import EMA
from policies.idql.policy import IDQLConfig, IDQLPolicy
from policies.runtime import DiffusionRuntime

L, TO, T, TA = 12, 2, 8, 4
"""Episode length; To, T, Ta of every tiny policy here."""
TINY = {
    "obs_keys": ("robot0_eef_pos",),
    "n_obs_steps": TO,
    "horizon": T,
    "n_action_steps": TA,
    "down_dims": (8, 16),
    "diffusion_step_embed_dim": 8,
    "n_groups": 4,
    "sampler": "ddim",
    "num_inference_steps": 4,
    "critic_hidden": (64, 64),
    "num_samples": 4,
}
CPU = torch.device("cpu")


def episode(episode_id: str, start: np.ndarray, good: bool, success: bool) -> Episode:
    """L steps of a constant action, +0.8 (``good``) or -0.8 on x, moving the position 0.2 a
    step that way; ``success`` is the episode's env_success (no recorded rewards)."""
    actions = np.zeros((L, 2), np.float32)
    actions[:, 0] = 0.8 if good else -0.8
    moved = np.concatenate([np.zeros((1, 3)), np.pad(actions[:-1], ((0, 0), (0, 1)))])
    pos = (start + 0.25 * np.cumsum(moved, axis=0)).astype(np.float32)
    steps = StepBlock(
        t_ns=np.arange(L, dtype=np.int64) * 50_000_000, actions=actions, obs={"robot0_eef_pos": pos}
    )
    meta = EpisodeMeta(
        episode_id=episode_id,
        task="Lift",
        cell="cell-0",
        source="autonomous",
        n_steps=L,
        env_success=success,
    )
    return Episode(meta=meta, steps=steps)


def dataset(flip: bool = False, n_starts: int = 16) -> WindowDataset:
    """From each of ``n_starts`` start states a good and a bad episode; the good one succeeds
    (``flip``: the bad one does)."""
    starts = np.random.default_rng(0).uniform(-0.2, 0.2, (n_starts, 3))
    eps = [
        episode(f"e{i}-{int(good)}", s, good, good != flip)
        for i, s in enumerate(starts)
        for good in (True, False)
    ]
    return WindowDataset(eps, ("robot0_eef_pos",), T, TO, TA)


def tiny_policy(ds: WindowDataset, seed: int = 0, **overrides: object) -> IDQLPolicy:
    torch.manual_seed(seed)
    policy = IDQLPolicy(IDQLConfig(**{**TINY, **overrides}), ds.spec(algorithm="idql"))
    stats = ds.stats_data()
    policy.normalizer.fit({k: stats[k] for k in policy.normalized_keys})
    return policy


def batch_of(ds: WindowDataset, ids: np.ndarray) -> dict:
    return to_torch({**ds.batch(ids), **ds.transition_batch(ids)}, CPU)


def train_critic(ds: WindowDataset, steps: int = 150) -> IDQLPolicy:
    """The critic alone (V + Q losses, Adam, Polyak after every step) on all windows at once."""
    policy = tiny_policy(ds, target_update=0.05)
    optimizer = torch.optim.Adam(policy.critic.parameters(), lr=3e-3)
    batch = batch_of(ds, np.arange(len(ds)))
    for _ in range(steps):
        v_loss, q_loss = policy.critic_losses(batch)
        optimizer.zero_grad()
        (v_loss + q_loss).backward()
        optimizer.step()
        policy.after_step()
    return policy


def held_obs(n: int = 16) -> dict[str, torch.Tensor]:
    """Start-state windows (the first frame repeated) of ``n`` start states not trained on."""
    starts = np.random.default_rng(99).uniform(-0.2, 0.2, (n, 3))
    return {"robot0_eef_pos": torch.tensor(np.repeat(starts[:, None], TO, 1), dtype=torch.float32)}


def constant_chunks(n: int, x: float) -> torch.Tensor:
    chunk = torch.zeros(n, TA, 2)
    chunk[..., 0] = x
    return chunk


def test_critic_ranks_the_successful_chunks_above_the_failed_ones():
    # success is 11 steps (3 chunks) away from a start state: the margin there needs the sparse
    # reward at the success step AND its propagation by the TD target (without bootstrapping
    # the margin is ~0, without the reward < 0.25, never terminal: Q ~ 6)
    obs = held_obs()
    for flip in (False, True):
        policy = train_critic(dataset(flip))
        good, bad = (policy.score(obs, constant_chunks(16, x)) for x in (0.8, -0.8))
        won, lost = (bad, good) if flip else (good, bad)
        assert (won - lost).min() > 0.5, (flip, won, lost)
        assert ((won > 0.7) & (won < 1.1)).all(), won  # gamma^11 = 0.895: the success, discounted


def test_idql_trains_checkpoints_loads_and_picks_the_best_proposal(tmp_path):
    table = {
        "algorithm": "idql",
        "name": "idql-tiny",
        **{k: list(v) if isinstance(v, tuple) else v for k, v in TINY.items()},
        "critic_hidden": [32, 32],
    }
    cfg = load_experiment(
        {
            "policy": table,
            "data": {"autonomous_filter": "all"},
            "train": {
                "steps": 4,
                "batch_size": 16,
                "lr_warmup_steps": 1,
                "log_every": 2,
                "num_threads": 1,
            },
        }
    )
    assert isinstance(cfg.policy, IDQLConfig) and algorithm_of(cfg.policy) == "idql"
    ds = dataset(n_starts=4)
    result = train(cfg, ds, tmp_path / "run", progress=False)
    meta, m = result.checkpoint, result.metrics
    assert meta.algorithm == "idql" and meta.spec.algorithm == "idql" and meta.step == 4
    # each loss term logged beside the sum (whether actor and critic have flattened)
    assert m["losses/train"] == pytest.approx(
        m["losses/actor"] + m["losses/v"] + m["losses/q"], rel=1e-5
    )
    path = tmp_path / "run" / "checkpoints" / f"{meta.version}.safetensors"
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["config"]["policy"]["algorithm"] == "idql"
    assert sidecar["config"]["policy"]["num_samples"] == 4
    policy, loaded = load_checkpoint(path)
    assert isinstance(policy, IDQLPolicy) and loaded.version == meta.version
    assert not policy.critic.q1_target[0].weight.requires_grad
    # resumable: the optimizer state (trainable parameters only) is restored
    assert train(with_steps(cfg, 6), ds, tmp_path / "run", progress=False).checkpoint.step == 6

    obs = {k: v[:, :TO] for k, v in batch_of(ds, np.array([0, 5, 17]))["obs"].items()}
    assert policy.config.selection == "expectile"  # IDQL's own extraction is the default
    drawn = policy.predict_action(obs, torch.Generator().manual_seed(7))
    torch.testing.assert_close(policy.predict_action(obs, torch.Generator().manual_seed(7)), drawn)
    object.__setattr__(policy.config, "selection", "greedy")  # the named option
    a = policy.predict_action(obs, torch.Generator().manual_seed(7))
    assert a.shape == (3, TA, 2) and torch.isfinite(a).all()
    torch.testing.assert_close(policy.predict_action(obs, torch.Generator().manual_seed(7)), a)
    assert not torch.equal(policy.predict_action(obs, torch.Generator().manual_seed(8)), a)
    chunks, scores = policy.propose(obs, torch.Generator().manual_seed(7))
    assert chunks.shape == (3, 4, TA, 2) and scores.shape == (3, 4)
    assert (scores.std(dim=1) > 0).all()  # the proposals differ in score
    best = scores.argmax(dim=1)
    torch.testing.assert_close(a, chunks[torch.arange(3), best])
    torch.testing.assert_close(policy.score(obs, a), scores.max(dim=1).values)
    # softmax selection: seeded, and the argmax as the temperature goes to 0
    object.__setattr__(policy.config, "selection", "softmax")
    object.__setattr__(policy.config, "temperature", 1e-6)
    torch.testing.assert_close(policy.predict_action(obs, torch.Generator().manual_seed(7)), a)
    object.__setattr__(policy.config, "temperature", 100.0)
    picks = {
        tuple(policy.select(scores, torch.Generator().manual_seed(s)).tolist()) for s in range(20)
    }
    assert len(picks) > 1 and all(0 <= i < 4 for p in picks for i in p)
    # autoil eval --set: K = 1 is the actor alone; only inference fields, each validated
    set_inference(policy, {"num_samples": "1", "selection": "greedy"})
    assert policy.config.num_samples == 1 and policy.config.temperature == 100.0
    torch.testing.assert_close(
        policy.predict_action(obs, torch.Generator().manual_seed(7)),
        DiffusionPolicy.predict_action(policy, obs, torch.Generator().manual_seed(7)),
    )
    for bad, match in (
        ({"horizon": "8"}, "cannot be set at inference"),
        ({"num_samples": "0"}, "num_samples must be >= 1"),
        ({"num_samples": "two"}, "is not a valid int"),
        ({"selection": "best"}, "selection must be one of"),
    ):
        with pytest.raises(ValueError, match=match):
            set_inference(policy, bad)
    assert policy.config.num_samples == 1  # a refused change leaves the config as it was
    with pytest.raises(ValueError, match="settable: none"):
        set_inference(DiffusionPolicy(policy.config, policy.spec), {"num_samples": "2"})
    assert parse_overrides(["num_samples=1", " selection = softmax"]) == {
        "num_samples": "1",
        "selection": "softmax",
    }
    for bad in (["num_samples"], ["=1"], ["k=1", "k=2"]):
        with pytest.raises(ValueError, match="--set"):
            parse_overrides(bad)
    # the actors' runtime: (Ta, Da) from the last To observations
    runtime = DiffusionRuntime.from_path(path, seed=3)
    first = [{"robot0_eef_pos": obs["robot0_eef_pos"][0, j].numpy()} for j in range(TO)]
    chunk = runtime.predict_action(first)
    assert chunk.shape == (TA, 2) and chunk.dtype == np.float32
    runtime.reseed(3)
    np.testing.assert_array_equal(runtime.predict_action(first), chunk)


def test_expectile_selection_resamples_by_the_critics_importance_weights():
    """IDQL's extraction: proposal i of a state is drawn with probability proportional to
    |tau - 1(Q_i < V)| / |Q_i - V| — not the argmax. Frequencies over many seeded draws follow
    the weights (a chi-square-sized tolerance), the floor keeps a Q = V proposal finite, and a
    greedy policy would pick one index only."""
    ds = dataset(n_starts=2)
    policy = tiny_policy(ds, expectile=0.7, resample_eps=1e-3)
    scores = torch.tensor([[0.10, 0.50, 0.55, 0.90], [0.2995, 0.30, 0.20, 0.80]])
    values = torch.tensor([0.5, 0.3])
    w = policy.expectile_weights(scores, values)
    expected = torch.tensor(
        [
            [0.3 / 0.4, 0.7 / 1e-3, 0.7 / 0.05, 0.7 / 0.4],  # Q = V: the floor, tau's side
            [0.3 / 1e-3, 0.7 / 1e-3, 0.3 / 0.1, 0.7 / 0.5],  # |Q - V| < eps: the floor too
        ]
    )
    torch.testing.assert_close(w, expected, rtol=1e-4, atol=1e-4)
    n = 20_000
    rep_scores, rep_values = scores.repeat(n, 1), values.repeat(n)
    picks = policy.select(rep_scores, torch.Generator().manual_seed(0), rep_values)
    for row in range(2):
        got = torch.bincount(picks.view(n, 2)[:, row], minlength=4).double() / n
        p = (w[row] / w[row].sum()).double()
        assert torch.all((got - p).abs() <= 4 * torch.sqrt(p * (1 - p) / n) + 1e-3), (got, p)
    assert (picks.view(n, 2)[:, 0] != scores[0].argmax()).any()  # not the argmax alone
    with pytest.raises(ValueError, match="needs V"):
        policy.select(scores, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="resample_eps"):
        IDQLConfig(resample_eps=0.0)


def test_target_networks_move_only_by_polyak():
    ds = dataset(n_starts=2)
    policy = tiny_policy(ds)
    critic = policy.critic
    targets = [*critic.q1_target.parameters(), *critic.q2_target.parameters()]
    optimizer = make_optimizer(policy, TrainConfig(lr=1e-2, weight_decay=0.5))
    in_optimizer = {id(p) for g in optimizer.param_groups for p in g["params"]}
    assert not any(id(p) in in_optimizer for p in targets)
    assert all(id(p) in in_optimizer for p in policy.parameters() if p.requires_grad)
    assert all(id(p) in in_optimizer for p in critic.q1.parameters())
    before = [p.detach().clone() for p in targets]
    policy.compute_loss(batch_of(ds, np.arange(16))).backward()
    optimizer.step()  # weight decay 0.5 and lr 1e-2: the targets would move if it saw them
    assert all(torch.equal(p, b) for p, b in zip(targets, before))
    online = [*critic.q1.parameters(), *critic.q2.parameters()]
    assert not torch.equal(online[0], before[0])
    policy.after_step()
    for p, b, o in zip(targets, before, online):
        torch.testing.assert_close(p, b + 0.005 * (o.detach() - b))
    ema = EMA(policy)  # the EMA copies targets (no gradients), it does not average them
    policy.after_step()
    ema.step(policy)
    torch.testing.assert_close(ema.averaged.critic.q1_target[0].weight, critic.q1_target[0].weight)


def test_critic_weight_scales_only_the_critic_gradients():
    ds = dataset(n_starts=2)
    batch = batch_of(ds, np.arange(16))
    grads, losses = {}, {}
    for w in (0.0, 1.0):
        policy = tiny_policy(ds, critic_weight=w)
        loss = policy.compute_loss(batch, torch.Generator().manual_seed(0))
        loss.backward()
        grads[w] = {n: p.grad.clone() for n, p in policy.named_parameters() if p.requires_grad}
        losses[w] = loss.item()
    terms = policy.loss_terms(batch, torch.Generator().manual_seed(0))
    assert losses[1.0] - losses[0.0] == pytest.approx((terms["v"] + terms["q"]).item(), rel=1e-5)
    assert losses[0.0] == pytest.approx(terms["actor"].item(), rel=1e-5)
    for name, g in grads[1.0].items():
        if name.startswith("critic."):  # weight 0: the critic gets zero gradients
            assert not grads[0.0][name].any(), name
        else:  # the actor's gradients do not see the critic
            torch.testing.assert_close(g, grads[0.0][name], msg=name)
    assert any(g.abs().sum() > 0 for n, g in grads[1.0].items() if n.startswith("critic.q1."))
    assert any(g.abs().sum() > 0 for n, g in grads[1.0].items() if n.startswith("critic.v."))


def test_transitions_reach_idql_batches_only():
    ds = dataset(n_starts=2)
    ids = np.arange(8)
    idql = next_batch(ds, ids, tiny_policy(ds), CPU)
    assert {"reward_step", "bootstrap_steps", "done", "valid", "next_obs"} <= set(idql)
    dp_config = DiffusionConfig(
        **{k: v for k, v in TINY.items() if k not in ("critic_hidden", "num_samples")}
    )
    plain = next_batch(ds, ids, DiffusionPolicy(dp_config, ds.spec()), CPU)
    assert set(plain) == {"obs", "action"}
    with pytest.raises(KeyError, match="transition_batch"):
        tiny_policy(ds).compute_loss(to_torch(ds.batch(ids), CPU))


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("selection", "best", "is not one of"),
        ("expectile", 0.0, r"expectile must lie in \(0, 1\)"),
        ("expectile", 1.0, r"expectile must lie in \(0, 1\)"),
        ("expectile", 1.5, r"expectile must lie in \(0, 1\)"),
        ("num_samples", 0, "num_samples must be >= 1"),
        ("temperature", 0.0, "temperature must be > 0"),
        ("discount", 0.0, r"discount must lie in \(0, 1\]"),
        ("target_update", 0.0, r"target_update must lie in \(0, 1\]"),
        ("critic_hidden", [], "critic_hidden must be positive widths"),
        ("cameras", ["agentview"], "low-dim observations only"),
        ("num_inference_steps", 0, "num_inference_steps must lie in"),  # Diffusion Policy's checks
    ],
)
def test_bad_idql_tables_are_clear_errors(key, value, match):
    with pytest.raises(ConfigError, match=match):
        load_experiment({"policy": {"algorithm": "idql", key: value}})


def test_config_classes_are_matched_exactly():
    with pytest.raises(ValueError, match="selection must be one of"):
        IDQLConfig(selection="best")  # type: ignore[arg-type]
    assert algorithm_of(IDQLConfig()) == "idql" and algorithm_of(DiffusionConfig()) == "diffusion"
    assert IDQLConfig().name == "idql" and IDQLConfig().num_samples == 16
