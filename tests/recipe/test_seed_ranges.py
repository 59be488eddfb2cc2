"""Recipe config checks at load: seed ranges of human, autonomous and evaluation episodes never
overlap (for any number of cells), and pretrain_finetune names its pre-training steps."""

import pytest

from autoil.recipe.config import RecipeConfig, auto_seed, human_seed, seed_ranges


@pytest.mark.parametrize("resets", [False, True])
def test_default_layout_is_disjoint_for_many_cells(resets):
    r = RecipeConfig(
        actors=8,
        rounds=3,
        n_human=200,
        n_autonomous=500,
        eval_trials=200,
        eval_seed=500_000,
        resets=resets,
    )
    spans = sorted((lo, hi) for _, lo, hi in seed_ranges(r))
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
    assert len(spans) == 1 + 8 * (1 + 3)
    assert human_seed(3, 5) == 30_005 and auto_seed(2, 1, 0) == 2_210_000


def test_overlaps_are_errors_naming_the_ranges():
    with pytest.raises(ValueError, match=r"human cell 0 \[0, 20\) and evaluation \[10, 60\)"):
        RecipeConfig(resets=False, eval_seed=10, eval_trials=50)
    with pytest.raises(ValueError, match=r"human cell 10 \[100000, 100020\) and evaluation"):
        RecipeConfig(resets=False, actors=11)  # the 11th cell reaches the evaluation seeds
    with pytest.raises(
        ValueError,
        match=r"autonomous round 1 cell 0 \[2100000, 2110001\) and "
        r"autonomous round 1 cell 1",
    ):
        RecipeConfig(resets=False, n_autonomous=10_001)
    with pytest.raises(ValueError, match=r"reset draws.*reset draws"):
        RecipeConfig(rounds=10)  # round 10's draws meet cell 1's human draws


def test_pretrain_finetune_needs_its_steps():
    with pytest.raises(ValueError, match="pretrain_steps"):
        RecipeConfig(train_mode="pretrain_finetune")
    assert RecipeConfig(train_mode="pretrain_finetune", pretrain_steps=100).pretrain_steps == 100
    with pytest.raises(ValueError, match="eval_success_rule"):
        RecipeConfig(eval_success_rule="last")
    with pytest.raises(ValueError, match="recipe.success_rule"):
        RecipeConfig(success_rule="last")


def test_collection_and_evaluation_share_one_success_rule(tmp_path) -> None:
    """Issue 40: filter F, N_A and the collection rate count success as the evaluation does
    (``recipe.success_rule``, the reference's ``any`` by default); a different evaluation rule
    is a warning in the report, a different ``[actor]`` rule an error."""
    from autoil.recipe import Conductor
    from bus.errors import ConfigError

    r = RecipeConfig()
    assert r.success_rule == "any" and r.eval_rule == "any"  # the reference protocol
    assert RecipeConfig(success_rule="final").eval_rule == "final"
    assert RecipeConfig(success_rule="final", eval_success_rule="any").eval_rule == "any"
    (tmp_path / "a.toml").write_text('[recipe]\nsuccess_rule = "final"\n')
    assert Conductor(tmp_path / "a.toml", tmp_path / "run-a").warnings == []
    (tmp_path / "b.toml").write_text('[recipe]\neval_success_rule = "final"\n')
    (warning,) = Conductor(tmp_path / "b.toml", tmp_path / "run-b").warnings
    assert "differs from recipe.success_rule" in warning
    (tmp_path / "c.toml").write_text('[actor]\nsuccess_rule = "final"\n')
    with pytest.raises(ConfigError, match="scores every episode"):
        Conductor(tmp_path / "c.toml", tmp_path / "run-c")
