"""What one ``TrainRequest`` asks the learner to train: its mode, steps, seed and sources applied
to the learner's experiment (``autoil learner``, learner.service)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from bus.messages import TrainRequest
from learner.train import ExperimentConfig, with_steps

REQUEST_MODES = ("scratch", "finetune", "pretrain_finetune")


def request_experiment(
    exp: ExperimentConfig, req: TrainRequest, parent: Path | None
) -> ExperimentConfig:
    """The experiment ``req`` asks for; ValueError for what it cannot honour.

    ``req.mode``, ``req.steps`` and ``params["seed"]`` override ``[train]``: ``finetune`` from
    ``parent`` (required); ``pretrain_finetune`` with ``params["pretrain_steps"]`` (required, >= 1)
    pre-training steps on the autonomous episodes before ``steps`` on the mixture.
    ``params["sources"]`` (comma-separated) trains on those sources only; with one source the
    mixture is that source (e.g. round 0 of the recipe: pi_0 on D_H alone, whatever weights
    ``[data]`` gives the mix).
    """
    if req.mode not in REQUEST_MODES:
        raise ValueError(f"unknown training mode {req.mode!r} (known: {', '.join(REQUEST_MODES)})")
    tc = replace(with_steps(exp, req.steps).train, mode=req.mode)
    if "seed" in req.params:  # e.g. the members of a novelty ensemble: same data, other seeds
        try:
            tc = replace(tc, seed=int(req.params["seed"]))
        except ValueError as exc:
            raise ValueError(f"params.seed must be an integer: {exc}") from exc
    if req.mode == "finetune":
        if parent is None:
            raise ValueError("finetune needs a parent: params.init_version or an earlier round")
        tc = replace(tc, init_checkpoint=str(parent))
    if req.mode == "pretrain_finetune":
        try:
            pre = int(req.params.get("pretrain_steps", "0"))
        except ValueError as exc:
            raise ValueError(f"params.pretrain_steps must be an integer: {exc}") from exc
        if pre < 1:
            raise ValueError(
                "pretrain_finetune needs params.pretrain_steps >= 1 (the steps of the "
                "pre-training phase on the autonomous episodes)"
            )
        tc = replace(tc, pretrain_steps=pre)
    data = exp.data
    if req.params.get("sources"):
        sources = tuple(s for s in req.params["sources"].split(",") if s)
        unknown = [s for s in sources if s not in data.sources]
        if unknown:
            raise ValueError(
                f"params.sources: {unknown[0]!r} is not in data.sources {list(data.sources)}"
            )
        data = replace(data, sources=sources)
        if len(sources) == 1:
            data = replace(data, mixture="aggregate", weights={})
    return replace(exp, train=tc, data=data)
