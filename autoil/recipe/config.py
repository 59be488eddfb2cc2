"""The ``[recipe]`` table (:class:`RecipeConfig`), the run's state on disk (:class:`RunState`)."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.keys import check_id


class RecipeError(RuntimeError):
    """The run cannot go on; the message says why and what to do."""


@dataclass(frozen=True)
class RecipeConfig:
    """The ``[recipe]`` table: every knob of the recipe (the learner's are ``[policy] [train]
    [data]`` of the same file)."""

    name: str = "run"
    """Run name: the run id is ``<name>-<start time>``; recorded in every episode."""
    task: str = "Lift"
    """robosuite task of every cell."""
    n_human: int = 20
    """N_H: human demonstrations (``human = scripted``)."""
    human: str = "scripted"
    """Where they come from: ``scripted`` (the demonstrator on the run's cells) or ``robomimic``
    (import every demo of ``human_file``)."""
    human_file: str = ""
    """robomimic HDF5 file for ``human = robomimic``."""
    demo_quality: float = 0.9
    """Scripted demonstrator quality (1.0 crisp expert)."""
    rounds: int = 1
    """M: rounds of autonomous collection + retraining."""
    n_autonomous: int = 20
    """N_A: autonomous rollouts collected per round (before the filter)."""
    filter: str = "success"
    """F on autonomous rollouts, by the success service's tags: ``success`` or ``all``."""
    train_mode: str = "scratch"
    """Algorithm B's mode: ``scratch``, ``finetune`` (from pi_{i-1}) or ``pretrain_finetune``."""
    steps_first: int = 0
    """Gradient steps of round 0 (0: ``[train].steps``)."""
    steps: int = 0
    """Gradient steps of rounds >= 1 (0: ``[train].steps``)."""
    eval_trials: int = 200
    """Seeded evaluation trials per policy."""
    eval_seed: int = 100_000
    """Trial i starts from seed ``eval_seed + i``."""
    actors: int = 2
    """K: cells (``autoil actor`` processes) of the run."""
    resets: bool = True
    """Collection runs through ``autoil reset`` (plans, verification, accounting)."""
    reset_fail_prob: float = 0.0
    """Simulation: injected failure probability of every reset primitive."""
    sim_operator_s: float = 20.0
    """Simulation: a simulated operator resolves every operator request (a reset that failed
    ``max_retries + 1`` times) after this many seconds, counted as operator time in the effort
    account; 0: wait for a person (``autoil operator --resolve ID --seconds S``)."""
    stage_timeout_s: float = 6 * 3600.0
    """A stage taking longer than this stops the run."""

    def __post_init__(self) -> None:
        check_id(self.name, "recipe.name")
        check_id(self.task, "recipe.task")
        if self.human not in ("scripted", "robomimic"):
            raise ValueError(f"recipe.human must be 'scripted' or 'robomimic', got {self.human!r}")
        if self.human == "robomimic" and not self.human_file:
            raise ValueError("recipe.human = 'robomimic' needs recipe.human_file")
        if self.filter not in ("success", "all"):
            raise ValueError(f"recipe.filter must be 'success' or 'all', got {self.filter!r}")
        if self.train_mode not in ("scratch", "finetune", "pretrain_finetune"):
            raise ValueError(f"recipe.train_mode: unknown mode {self.train_mode!r}")
        for name in ("n_human", "rounds", "n_autonomous", "steps_first", "steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"recipe.{name} must be >= 0")
        if self.eval_trials < 1 or self.actors < 1:
            raise ValueError("recipe.eval_trials and recipe.actors must be >= 1")
        if not 0.0 <= self.sim_operator_s <= 3600.0:
            raise ValueError("recipe.sim_operator_s must lie in [0, 3600]")
        if not 0.0 <= self.reset_fail_prob < 1.0:
            raise ValueError("recipe.reset_fail_prob must lie in [0, 1)")

    def stages(self) -> list[str]:
        out = ["human", "train-0", "eval-0"]
        for i in range(1, self.rounds + 1):
            out += [f"collect-{i}", f"train-{i}", f"eval-{i}"]
        return out


@dataclass
class RunState:
    """``DIR/state.json``: the run id, the config's hash and every finished stage's record."""

    run_id: str
    config_hash: str
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> RunState:
        data = json.loads(path.read_text())
        return cls(data["run_id"], data["config_hash"], dict(data["stages"]))

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True))
        os.replace(tmp, path)
