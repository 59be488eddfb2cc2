"""Every shipped recipe config loads: [recipe], the experiment, and the cells' [actor] table."""

from __future__ import annotations

from pathlib import Path

import pytest

from actors.actor import ActorConfig
from autoil.recipe import RecipeConfig
from bus.config import load, read_toml
from learner.train import load_experiment
from reset_service.config import ResetConfig

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_shipped_config_loads(path: Path) -> None:
    data = read_toml(str(path))
    recipe = load(RecipeConfig, data, "recipe")
    exp = load_experiment(data)
    load(ActorConfig, data, "actor")
    load(ResetConfig, data, "reset")
    assert recipe.stages()[:3] == ["human", "train-0", "eval-0"]
    assert exp.policy.name and recipe.eval_trials >= 50


def test_the_four_recipes_exist() -> None:
    assert {p.stem for p in CONFIGS} >= {"lift_smoke", "lift", "square", "square_image"}
