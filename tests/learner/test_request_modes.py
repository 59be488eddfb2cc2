"""What a TrainRequest makes the learner service train: the mode and the steps of both phases
come from the request (the recipe), never quietly from ``[train]``; then the real training loop
on a tiny model shows pretrain_finetune pre-trains (its own checkpoint, the fine-tune's parent)."""

import json

import pytest

from bus.messages import TrainRequest
from learner.dataset import DataConfig
from learner.service import request_experiment
from learner.train import ExperimentConfig, TrainConfig, train
from tests.learner.test_train_modes import POLICY, dataset

BASE = ExperimentConfig(POLICY, TrainConfig(mode="scratch", steps=99, batch_size=8, lr_warmup_steps=1,
                                            log_every=1, num_threads=1),
                        DataConfig(mixture="weighted", weights={"human": 0.5, "autonomous": 0.5}))  # fmt: skip


def req(mode: str, steps: int | None = 3, **params: str) -> TrainRequest:
    return TrainRequest(request_id="r", policy="tiny", round=1, mode=mode, steps=steps, params=params)


def test_pretrain_finetune_request_really_pretrains(tmp_path):
    exp = request_experiment(BASE, req("pretrain_finetune", pretrain_steps="2"), None)
    assert (exp.train.mode, exp.train.pretrain_steps, exp.train.steps) == ("pretrain_finetune", 2, 3)
    result = train(exp, dataset(("human", "autonomous", "autonomous")), tmp_path, progress=False)
    (parent,) = result.checkpoint.parents
    pre = json.loads((tmp_path / "checkpoints" / f"{parent}.json").read_text())
    assert pre["step"] == 2 and result.checkpoint.step == 5
    assert result.metrics["train/pretrain_steps"] == 2 and result.metrics["train/finetune_steps"] == 3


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
