"""Evaluation noise is reseeded from every trial's seed: in ``autoil eval`` (the runtime's
``reseed``) and in an actor's ``Collector`` (the recipe's evaluation stage), on a real Lift cell
with a tiny real policy. Same checkpoint, same seeds -> identical rollouts; other seeds differ."""

import numpy as np
import pytest

from actors.collect import Collector, CollectorIdentity
from actors.recorder import ChunkPipe, EpisodeRecorder
from actors.runner import EpisodeLimits
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from policies.checkpoint import save_checkpoint
from policies.runtime import DiffusionRuntime
from tests.policies.tiny import tiny_policy


class ListSink:
    def __init__(self):
        self.chunks = []

    def put(self, chunk) -> None:
        self.chunks.append(chunk)


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    out = tmp_path_factory.mktemp("ck")
    meta = save_checkpoint(out, tiny_policy().eval(), step=0, config={})
    return DiffusionRuntime.from_path(out / f"{meta.version}.safetensors")


def sample(runtime, seed: int) -> np.ndarray:
    obs = {"robot0_eef_pos": np.full(3, 0.1, np.float32), "object": np.zeros(10, np.float32)}
    runtime.reseed(seed)
    return runtime.predict_action([obs, obs])


def test_reseed_fixes_the_samples(runtime):
    a, b, c = sample(runtime, 7), sample(runtime, 7), sample(runtime, 8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_collector_reseeds_a_learned_policy_per_episode(runtime):
    cell = RobosuiteCell(SimCellConfig(task="Lift", horizon=8, seed=0, hard_reset=False))
    sink = ListSink()
    pipe = ChunkPipe(sink)
    try:
        limits = EpisodeLimits(max_steps=8, n_action_steps=4, n_obs_steps=2)
        collector = Collector(cell, runtime, EpisodeRecorder(pipe), CollectorIdentity("c0"), limits)
        for seed in (5, 6, 5):
            collector.run_one(seed=seed)
        pipe.flush(timeout_s=30)
    finally:
        pipe.close()
        cell.close()
    actions = {}
    for ch in sink.chunks:
        actions.setdefault(ch.episode_id, []).append(ch.steps.actions)
    first, other, again = (np.concatenate(v) for v in actions.values())
    assert first.shape == (8, 7)
    assert np.array_equal(first, again)  # same seed: same initial state and the same noise
    assert not np.allclose(first, other)
