"""Chunk transitions for IDQL's critic (learner.transitions, WindowDataset.transition_batch):
sparse success rewards, terminals, time-out truncation, next observation windows."""

from __future__ import annotations

import numpy as np

from bus.messages import EpisodeMeta, StepBlock
from episodes.format import Episode
from learner.dataset import WindowDataset
from learner.transitions import chunk_transitions, success_step

L, TO, T, TA = 12, 2, 8, 4  # windows reach t_max = L - T + Ta + To - 2 = 8


def episode(eid: str, success: bool | None, rewards: np.ndarray | None = None) -> Episode:
    steps = StepBlock(
        t_ns=np.arange(L, dtype=np.int64),
        actions=np.zeros((L, 2), np.float32),
        obs={"x": np.arange(L, dtype=np.float32)[:, None]},
        rewards=rewards,
    )
    meta = EpisodeMeta(
        episode_id=eid, task="Lift", cell="c", source="autonomous", n_steps=L, env_success=success
    )
    return Episode(meta=meta, steps=steps)


def test_the_success_step_comes_from_rewards_else_env_success():
    assert success_step(episode("a", True)) == L - 1
    assert success_step(episode("b", False)) == -1 and success_step(episode("c", None)) == -1
    robosuite = np.zeros(L)
    robosuite[5:] = 1.0  # 1 wherever the task holds: the first of them is the success
    assert success_step(episode("d", False, robosuite)) == 5  # recorded rewards win
    assert success_step(episode("e", True, np.full(L, 0.5))) == -1


def test_a_success_tag_decides_where_the_learner_has_one():
    robosuite = np.zeros(L)
    robosuite[5:] = 1.0
    assert success_step(episode("a", False), "success") == L - 1  # the detector said success
    assert success_step(episode("b", True), "failure") == -1  # ... or failure: it decides
    assert success_step(episode("c", False, robosuite), "success") == 5  # step: first reward
    assert success_step(episode("d", True, robosuite), "failure") == -1
    eps = [episode("e", True), episode("f", False)]
    ds = WindowDataset(eps, ["x"], T, TO, TA, labels={"e": "failure", "f": "success"})
    assert ds.episode_success.tolist() == [-1, L - 1]
    assert WindowDataset(eps, ["x"], T, TO, TA).episode_success.tolist() == [L - 1, -1]


def test_a_success_is_terminal_where_a_transition_reaches_it():
    t = np.arange(9)
    tr = chunk_transitions(t, np.full(9, L - 1), np.full(9, L), TO, T, TA)
    # t + Ta <= t_max: a plain chunk to the window at t + Ta; later: the tail to the success
    np.testing.assert_array_equal(tr["reward_step"], [-1] * 5 + [6, 5, 4, 3])
    np.testing.assert_array_equal(tr["done"], [0] * 5 + [1] * 4)
    np.testing.assert_array_equal(tr["bootstrap_steps"], [TA] * 5 + [0] * 4)
    np.testing.assert_array_equal(tr["valid"], np.ones(9))
    np.testing.assert_array_equal(tr["next_steps"][:5], np.stack([t[:5] + 3, t[:5] + 4], 1))


def test_a_time_out_is_truncation_bootstrapped_from_the_last_window():
    t = np.arange(9)
    tr = chunk_transitions(t, np.full(9, -1), np.full(9, L), TO, T, TA)
    assert not tr["done"].any() and (tr["reward_step"] == -1).all() and tr["valid"].all()
    # tails bootstrap from t_max = 8 (the last state the critic is trained on), gamma^(L - t)
    np.testing.assert_array_equal(tr["bootstrap_steps"], [TA] * 5 + [7, 6, 5, 4])
    np.testing.assert_array_equal(tr["next_steps"][5:], [[7, 8]] * 4)


def test_windows_after_an_early_success_are_no_transitions():
    t = np.arange(9)
    tr = chunk_transitions(t, np.full(9, 5), np.full(9, L), TO, T, TA)
    np.testing.assert_array_equal(tr["valid"], [1] * 6 + [0] * 3)
    np.testing.assert_array_equal(tr["done"], [0, 0, 1, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(tr["reward_step"][:6], [-1, -1, 3, 2, 1, 0])


def test_transition_batch_gathers_the_next_window():
    ds = WindowDataset([episode("ok", True), episode("fail", False)], ["x"], T, TO, TA)
    assert ds.episode_success.tolist() == [L - 1, -1]
    ids = np.arange(len(ds))
    tr, windows = ds.transition_batch(ids), ds.batch(ids)
    assert len(ds) == 18 and tr["next_obs"]["x"].shape == (18, TO, 1)
    current = windows["obs"]["x"][:, -1, 0]  # x is the step index
    np.testing.assert_array_equal(current[:9], np.arange(9))
    nxt = tr["next_obs"]["x"][:, -1, 0]
    np.testing.assert_array_equal(nxt[:5], current[:5] + TA)
    np.testing.assert_array_equal(nxt[9 + 5 :], [8] * 4)  # the failure's tails: window t_max
    np.testing.assert_array_equal(tr["done"], [0] * 5 + [1] * 4 + [0] * 9)
