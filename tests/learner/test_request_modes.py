"""What a TrainRequest makes the learner service train: the mode and the steps of both phases
come from the request (the recipe), never quietly from ``[train]``; then the real training loop
on a tiny model shows pretrain_finetune pre-trains (its own checkpoint, the fine-tune's parent)."""

import json

import pytest

from bus.messages import TrainRequest
from learner.dataset import DataConfig
from learner.requests import request_experiment
from learner.train import ExperimentConfig, TrainConfig, train
from tests.learner.test_train_modes import POLICY, dataset

BASE = ExperimentConfig(
    POLICY,
    TrainConfig(
        mode="scratch", steps=99, batch_size=8, lr_warmup_steps=1, log_every=1, num_threads=1
    ),
    DataConfig(mixture="weighted", weights={"human": 0.5, "autonomous": 0.5}),
)


def req(mode: str, steps: int | None = 3, **params: str) -> TrainRequest:
    return TrainRequest(
        request_id="r", policy="tiny", round=1, mode=mode, steps=steps, params=params
    )


def test_pretrain_finetune_request_really_pretrains(tmp_path):
    exp = request_experiment(BASE, req("pretrain_finetune", pretrain_steps="2"), None)
    assert (exp.train.mode, exp.train.pretrain_steps, exp.train.steps) == (
        "pretrain_finetune",
        2,
        3,
    )
    result = train(exp, dataset(("human", "autonomous", "autonomous")), tmp_path, progress=False)
    (parent,) = result.checkpoint.parents
    pre = json.loads((tmp_path / "checkpoints" / f"{parent}.json").read_text())
    assert pre["step"] == 2 and result.checkpoint.step == 5
    assert (
        result.metrics["train/pretrain_steps"] == 2 and result.metrics["train/finetune_steps"] == 3
    )


def test_requests_that_cannot_be_honoured_are_errors(tmp_path):
    with pytest.raises(ValueError, match="pretrain_steps"):
        request_experiment(BASE, req("pretrain_finetune"), None)
    with pytest.raises(ValueError, match="parent"):
        request_experiment(BASE, req("finetune"), None)
    with pytest.raises(ValueError, match="not in data.sources"):
        request_experiment(BASE, req("scratch", sources="evaluation"), None)
    scratch = request_experiment(BASE, req("scratch", steps=None), None)
    assert scratch.train.mode == "scratch" and scratch.train.steps == 99
    parent = tmp_path / "p.safetensors"
    assert request_experiment(BASE, req("finetune"), parent).train.init_checkpoint == str(parent)
    # round 0 of the recipe: D_H alone, so the one source is the whole mixture
    human = request_experiment(BASE, req("scratch", sources="human"), None).data
    assert human.sources == ("human",) and human.mixture == "aggregate" and not human.weights


def test_ensemble_members_are_stored_not_announced_and_weight_the_next_round(
    store_factory, tmp_path
):
    """The recipe's novelty stages through a real (in-process) learner and store: a request with
    ``seed`` trains with that seed, ``announce = "false"`` stores the checkpoint without
    announcing it (the newest announcement stays the policy's), and ``novelty_ensemble`` makes
    the learner score the autonomous windows with those checkpoints and sample by the weights
    (scores in the run's novelty.npz, ESS in the metrics)."""
    import numpy as np

    from episodes.store_client import get_checkpoint, send_episode
    from episodes.synthetic import synthetic_episode
    from learner.novelty import NoveltyConfig
    from learner.service import Learner, LearnerConfig

    s = store_factory()
    for i, source in enumerate(("human", "human", "autonomous", "autonomous")):
        send_episode(
            s.client,
            synthetic_episode(
                f"e{i}", 20, seed=i, source=source, round=int(source == "autonomous")
            ),
        )
    exp = ExperimentConfig(POLICY, BASE.train, DataConfig(mixture="aggregate"))
    learner = Learner(
        s.client,
        LearnerConfig(work_dir=str(tmp_path / "w"), autonomous_filter="all"),
        exp,
        NoveltyConfig(members=2, samples=2),
    )
    try:

        def run(request_id: str, **params: str):
            res = learner.run_request(
                TrainRequest(
                    request_id=request_id,
                    policy="tiny",
                    round=0,
                    mode="scratch",
                    steps=2,
                    params={"max_round": "0", **params},
                )
            )
            assert res.ok, res.reason
            return res

        pi0 = run("pi0")
        assert learner.latest.version == pi0.version
        sibling = run("sib", seed="7", announce="false")
        assert sibling.version != pi0.version  # another seed: other weights
        assert learner.latest.version == pi0.version  # the sibling was not announced
        assert get_checkpoint(s.client, f"tiny.{sibling.version}")  # but it is in the store
        weighted = learner.run_request(
            TrainRequest(
                request_id="r1",
                policy="tiny",
                round=1,
                mode="scratch",
                steps=2,
                params={"novelty_ensemble": f"{pi0.version},{sibling.version}"},
            )
        )
        assert weighted.ok, weighted.reason
        assert weighted.metrics["novelty/windows"] > 0 and weighted.metrics["novelty/ess"] > 0
        (npz,) = (tmp_path / "w").glob("round-1-r1/novelty.npz")
        scores = np.load(npz)
        assert set(scores["episode_id"]) == {"e2", "e3"}  # the autonomous windows only
        assert np.isclose(scores["weight"].mean(), 1.0) and scores["novelty"].std() > 0
    finally:
        learner.hb.stop()
        learner.telemetry.close()


from tests.replay_store.conftest import store_factory  # noqa: E402,F401 - the in-process store
