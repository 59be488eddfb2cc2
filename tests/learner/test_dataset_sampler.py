"""Training windows (reference padding) and the mixture sampler."""

import numpy as np
import pytest

from bus.messages import EpisodeMeta, StepBlock
from episodes.format import Episode
from learner.dataset import DataConfig, WindowDataset, select_episodes
from learner.sampler import MixtureSampler


def episode(
    eid: str, n: int, source: str = "human", success: bool = True, base: float = 0.0
) -> Episode:
    steps = StepBlock(
        t_ns=np.arange(n, dtype=np.int64),
        actions=(base + np.arange(n, dtype=np.float32))[:, None].repeat(2, 1),
        obs={"x": (base + 100 + np.arange(n, dtype=np.float32))[:, None]},
    )
    meta = EpisodeMeta(
        episode_id=eid, task="Lift", cell="c", source=source, n_steps=n, env_success=success
    )
    return Episode(meta=meta, steps=steps)


def test_windows_pad_like_the_reference():
    # T=4, To=2, Ta=3: pad_before=1, pad_after=2 -> starts -1 .. L-T+2
    ds = WindowDataset([episode("a", 5), episode("b", 3, base=1000)], ["x"], 4, 2, 3)
    assert len(ds) == (5 - 4 + 2 + 1 + 1) + (3 - 4 + 2 + 1 + 1)
    b = ds.batch(np.arange(len(ds)))
    acts, obs = b["action"][:, :, 0], b["obs"]["x"][:, :, 0]
    assert acts[0].tolist() == [0, 0, 1, 2]  # first frame repeated before the start
    assert obs[0].tolist() == [100, 100]  # obs: first To steps only
    assert acts[4].tolist() == [3, 4, 4, 4]  # last action repeated after the end
    assert obs[4].tolist() == [103, 104]
    assert acts[5].tolist() == [1000, 1000, 1001, 1002]  # never crosses episodes
    assert acts[-1].tolist() == [1001, 1002, 1002, 1002] and obs[-1].tolist() == [1101, 1102]
    spec = ds.spec()
    assert spec.obs["x"].shape == (1,) and spec.action_dim == 2


def test_selection_applies_filter_f():
    eps = [
        episode("h", 3),
        episode("a1", 3, "autonomous", True),
        episode("a2", 3, "autonomous", False),
    ]
    assert [e.meta.episode_id for e in select_episodes(eps, DataConfig())] == ["h", "a1"]
    cfg = DataConfig(autonomous_filter="all", sources=("autonomous",))
    assert [e.meta.episode_id for e in select_episodes(eps, cfg)] == ["a1", "a2"]


def test_fifty_fifty_mixture():
    sources = np.array(["human"] * 100 + ["autonomous"] * 900)
    s = MixtureSampler(sources, weights={"human": 0.5, "autonomous": 0.5}, seed=0)
    ids = np.concatenate([s.sample(256) for _ in range(40)])
    assert abs(np.mean(sources[ids] == "human") - 0.5) < 0.03
    agg = MixtureSampler(sources, seed=0)  # plain aggregation: proportional to window counts
    assert abs(np.mean(sources[agg.sample(10_000)] == "human") - 0.1) < 0.02
    again = MixtureSampler(sources, weights={"human": 0.5, "autonomous": 0.5}, seed=0)
    assert np.array_equal(
        again.sample(256),
        MixtureSampler(sources, weights={"human": 0.5, "autonomous": 0.5}, seed=0).sample(256),
    )  # seeded


def test_per_sample_weight_hook_and_errors():
    sources = np.array(["human"] * 10)
    s = MixtureSampler(sources, sample_weight=lambda ids: (ids == 3).astype(float), seed=1)
    assert set(s.sample(100).tolist()) == {3}
    with pytest.raises(ValueError):
        MixtureSampler(sources, sample_weight=lambda ids: -np.ones(len(ids)))
    with pytest.raises(ValueError):  # a source without a weight
        MixtureSampler(np.array(["human", "autonomous"]), weights={"human": 1.0})


def test_finds_files_in_a_store_root_and_a_plain_directory(tmp_path):
    from episodes.format import write_episode
    from learner.dataset import find_episode_files, load_episodes

    store = tmp_path / "store"
    write_episode(store / "episodes" / "Lift" / "a.mcap", episode("a", 4))
    (store / "episodes" / "Lift" / "b.mcap.partial").write_bytes(b"crashed")
    (store / "index.sqlite").write_bytes(b"")
    assert [p.name for p in find_episode_files(store)] == ["a.mcap"]
    plain = tmp_path / "plain"
    write_episode(plain / "c.mcap", episode("c", 4))
    assert [e.meta.episode_id for e in load_episodes(plain, DataConfig())] == ["c"]


def test_training_order_does_not_follow_commit_order(tmp_path):
    """Two runs of one config commit the same demonstrations in another order (the cells race),
    so their ids (commit time first) sort differently; the learner must still see one order."""
    from episodes.format import write_episode
    from episodes.synthetic import synthetic_episode
    from learner.dataset import load_episodes

    seeds = [1100000, 1100001, 1100002]
    for run, order in (("a", seeds), ("b", seeds[::-1])):
        (tmp_path / run).mkdir()
        for i, seed in enumerate(order):  # ids by commit time: the first committed sorts first
            eid = f"cell-{seed % 2}-{i:03d}-{run}"
            write_episode(
                tmp_path / run / f"{eid}.mcap",
                synthetic_episode(eid, 12 + seed % 3, seed=seed, source="human"),
            )
        write_episode(
            tmp_path / run / "cell-0-999-x.mcap",  # an autonomous one
            synthetic_episode("cell-0-999-x", 9, seed=5, round=1),
        )
    cfg = DataConfig(sources=("human", "autonomous"), autonomous_filter="all")
    a, b = (load_episodes(tmp_path / run, cfg) for run in ("a", "b"))
    assert [e.meta.seed for e in a] == [e.meta.seed for e in b] == [5] + seeds  # by source
    keys = ["robot0_eef_pos"]
    da, db = (WindowDataset(x, keys, 4, 2, 3) for x in (a, b))
    assert np.array_equal(da.actions, db.actions) and np.array_equal(
        da.obs[keys[0]], db.obs[keys[0]]
    )
