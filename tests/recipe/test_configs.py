"""Every shipped recipe config loads: [recipe], the experiment, and the cells' [actor] table."""

from __future__ import annotations

from pathlib import Path

import pytest

from actors.actor import ActorConfig
from autoil.recipe import RecipeConfig
from autoil.recipe.config import check_algorithm_b
from bus.config import load, read_toml
from learner.train import load_experiment
from learner.variants import experiment_tables
from policies.algorithms import algorithm_of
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
    if "policy_b" in data:  # algorithm B: what `autoil learner --variant b` and the recipe check
        b = load_experiment(experiment_tables(data, "b"))
        check_algorithm_b(recipe, exp, b)
        if algorithm_of(b.policy) == "idql":
            assert recipe.filter == "all"  # the critic needs the failures too


def test_every_algorithm_is_shipped_as_b_and_sub() -> None:
    algorithms = {
        p.stem: algorithm_of(load_experiment(experiment_tables(read_toml(str(p)), "b")).policy)
        for p in CONFIGS
        if "policy_b" in read_toml(str(p))
    }
    assert algorithms == {"lift_smoke_act_b": "act", "lift_smoke_idql_b": "idql"}
    sub = read_toml(str(CONFIGS[0].parent / "lift_smoke_sub.toml"))
    assert sub["recipe"]["filter"] == "all" and "policy_b" not in sub


def test_each_strategy_has_a_recipe() -> None:
    """configs/lift_guided, lift_novelty, lift_ood: the study's strategies, one key apart from the
    plain recipe (configs/lift_smoke.toml)."""
    recipes = {p.stem: load(RecipeConfig, read_toml(str(p)), "recipe") for p in CONFIGS}
    assert recipes["lift_guided"].guided == "targeted_human" and recipes["lift_guided"].n_guided
    assert "guide-1" in recipes["lift_guided"].stages()
    assert recipes["lift_novelty"].novelty and "ensemble-1" in recipes["lift_novelty"].stages()
    ood = recipes["lift_ood"]
    assert ood.collect_variant and len(ood.eval_variants) == 2


def test_the_four_recipes_exist() -> None:
    assert {p.stem for p in CONFIGS} >= {"lift_smoke", "lift", "square", "square_image"}


STUDY = CONFIGS[0].parent / "study"
GRIDS = sorted(p for p in STUDY.glob("*.toml") if "experiment" in read_toml(str(p)))


@pytest.mark.parametrize("path", GRIDS, ids=[p.stem for p in GRIDS])
def test_shipped_study_grid_loads(path: Path) -> None:
    """Every cell of every shipped grid passes the checks `autoil experiment` makes first."""
    from autoil.experiment.grid import load_grid

    grid = load_grid(path)
    assert grid.cells and grid.name == path.stem.replace("_", "-")


def test_the_study_grids_are_shipped() -> None:
    assert {p.stem for p in GRIDS} == {
        "lift_pilot",
        "lift_plateau",
        "lift_scales",
        "lift_strategies",
        "lift_rounds",
        "lift_offline_rl",
        "lift_policies",
        "lift_seeds",
        "square_image_scales",
        "lift_guided",
        "lift_novelty",
        "lift_novelty_embedding",
        "lift_ood",
        "lift_scales_seeds",
        "lift_rounds_seeds",
        "lift_scales_nh5",
        "lift_strategies_seeds",
        "lift_offline_rl_seeds",
    }


def test_the_gpu_grid_trains_the_studys_diffusion_policy() -> None:
    """square_image_scales.toml: the study's scales, evaluation and Diffusion Policy
    (docs/study-protocol.md, "Defaults"), not the reference paper's larger image U-Net."""
    from autoil.experiment.grid import load_grid
    from learner.train import load_experiment
    from learner.variants import experiment_tables

    grid = load_grid(STUDY / "square_image_scales.toml")
    assert {
        (c.data["recipe"]["n_human"], c.data["recipe"]["n_autonomous_kept"]) for c in grid.cells
    } == {(10, 100), (10, 500), (50, 100), (50, 500)}
    for cell in grid.cells:
        exp = load_experiment(experiment_tables(cell.data))
        p, t = exp.policy, exp.train
        assert cell.data["recipe"]["task"] == "NutAssemblySquare"
        assert cell.data["recipe"]["eval_trials"] == 200
        assert (tuple(p.down_dims), p.diffusion_step_embed_dim, p.image_feature_dim) == (
            (256, 512, 1024),
            256,
            256,
        )
        assert (p.horizon, p.n_obs_steps, p.n_action_steps, p.kernel_size, p.n_groups) == (
            16,
            2,
            8,
            5,
            8,
        )
        assert (p.num_train_timesteps, p.sampler, p.num_inference_steps) == (100, "ddim", 10)
        assert (t.steps, t.batch_size, t.lr, t.weight_decay, t.lr_warmup_steps) == (
            500_000,
            64,
            1e-4,
            1e-6,
            1000,
        )
