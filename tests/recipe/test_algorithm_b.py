"""Algorithm B (``[policy_b]``, ``[train_b]``): which tables each learner reads, the checks at
config load, which policy each round's cells and train requests name, and the train request
answered by the one learner of two that trains that policy."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from autoil.recipe import stages
from autoil.recipe.conductor import Conductor
from bus import codec
from bus.errors import ConfigError
from bus.messages import TrainRequest, TrainResult
from learner.variants import experiment_tables
from tests.recipe.test_run import TINY

ACT_B = """
[policy_b]
algorithm = "act"
name = "act-tiny"
obs_keys = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
horizon = 8
n_action_steps = 4
dim_model = 16
n_heads = 2
dim_feedforward = 32
n_encoder_layers = 1
n_decoder_layers = 1
n_vae_encoder_layers = 1
latent_dim = 4

[train_b]
steps = 7
lr = 3e-4
"""


def _config(tmp_path: Path, extra: str = ACT_B, mode: str = "scratch") -> Path:
    text = TINY.read_text().split("\n[policy_b]")[0]  # the tiny recipe without its own B
    text = text.replace('train_mode = "scratch"', f'train_mode = "{mode}"')
    path = tmp_path / "b.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + extra)
    return path


def test_each_learner_reads_its_own_tables() -> None:
    data = {
        "policy": {"name": "a"},
        "train": {"steps": 5, "lr": 1e-3},
        "data": {"mixture": "aggregate"},
        "policy_b": {"name": "b", "algorithm": "act"},
        "train_b": {"steps": 9},
        "recipe": {},
    }
    assert experiment_tables(data) == {k: data[k] for k in ("policy", "train", "data")}
    b = experiment_tables(data, "b")
    assert b["policy"] == data["policy_b"] and b["data"] == data["data"]
    assert b["train"] == {"steps": 9, "lr": 1e-3}  # [train_b] over [train]
    with pytest.raises(ConfigError, match=r"no \[policy_b\]"):
        experiment_tables({"policy": {}}, "b")
    with pytest.raises(ConfigError, match="unknown variant"):
        experiment_tables(data, "c")


def test_rounds_after_the_first_use_b(tmp_path: Path) -> None:
    c = Conductor(_config(tmp_path), tmp_path / "run")
    assert (c.policy_of(0), c.policy_of(1), c.policy_of(2)) == ("dp-tiny", "act-tiny", "act-tiny")
    assert type(c.experiment_of(1).policy).__name__ == "ACTConfig"
    assert c.experiment_of(1).train.steps == 7 and c.experiment_of(0).train.steps == 20
    assert c.experiment_of(1).train.batch_size == c.experiment.train.batch_size  # from [train]
    without = Conductor(_config(tmp_path / "x", extra=""), tmp_path / "run-a")
    assert without.experiment_b is None and without.policy_of(1) == "dp-tiny"
    assert without.state.config_hash != c.state.config_hash  # B is part of what a resume checks


@pytest.mark.parametrize(
    ("extra", "mode", "message"),
    [
        (ACT_B.replace('name = "act-tiny"', 'name = "dp-tiny"'), "scratch", "a name of its own"),
        (ACT_B, "finetune", "fine-tune B"),
        (ACT_B.replace("n_heads = 2", "n_heads = 3"), "scratch", "dim_model"),
        ("[train_b]\nsteps = 3\n", "scratch", r"no \[policy_b\]"),
    ],
)
def test_bad_algorithm_b_is_a_clear_error(
    tmp_path: Path, extra: str, mode: str, message: str
) -> None:
    with pytest.raises((ConfigError, ValueError), match=message):
        Conductor(_config(tmp_path, extra, mode), tmp_path / "run")


class _Bus:
    """Answers a train request the way two learners would: each reply in turn."""

    def __init__(self, replies: list[TrainResult]):
        self.replies, self.keys = replies, SimpleNamespace(train_request=lambda: "learner/train")

    def query_all(
        self,
        key,
        msg,
        timeout_s=None,
        every=False,
        await_server=False,
    ):
        assert key == "learner/train" and isinstance(msg, TrainRequest) and every
        for r in self.replies:
            yield key, codec.encode(r)


def test_the_learner_of_the_policy_answers() -> None:
    req = TrainRequest(request_id="r1", policy="act-tiny", round=1)
    refusal = TrainResult(request_id="r1", ok=False, reason="this learner trains 'dp-tiny'")
    ok = TrainResult(request_id="r1", ok=True, reason="queued")
    assert stages._ask_learners(SimpleNamespace(bus=_Bus([refusal, ok])), req).ok
    assert stages._ask_learners(SimpleNamespace(bus=_Bus([ok, refusal])), req).ok
    got = stages._ask_learners(SimpleNamespace(bus=_Bus([refusal])), req)
    assert not got.ok and "dp-tiny" in got.reason
    with pytest.raises(TimeoutError, match="no learner answered"):
        stages._ask_learners(SimpleNamespace(bus=_Bus([])), req)


def test_a_missing_learner_of_algorithm_b_is_named_at_start(procs, tmp_path: Path) -> None:
    """A fleet with a learner for algorithm A only: the conductor names the missing policy and
    how to start its learner before any stage, not at train-1 after minutes of collection."""
    from autoil.recipe.config import RecipeError
    from bus.config import BusConfig
    from bus.session import Bus
    from tests.conftest import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    procs.store(str(tmp_path / "store"), ep)
    procs.learner(str(TINY), str(tmp_path / "learner"), ep, timeout_s=120)
    c = Conductor(TINY, tmp_path / "run", connect=(ep,))
    assert c.learners_needed() == {"dp-tiny": "", "idql-tiny": "b"}  # learner --variant
    c.bus = Bus(BusConfig(connect=(ep,)), "recipe", "recipe-test")
    try:
        with pytest.raises(
            RecipeError,
            match=r"no learner .* trains 'idql-tiny' \(learners "
            r"serve: dp-tiny\).*--variant b --id learner-b",
        ):
            c.wait_for_learners(timeout_s=3)
    finally:
        c.close()
