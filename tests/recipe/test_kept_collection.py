"""``recipe.n_autonomous_kept``: N_A counted in kept rollouts, as the study counts it.

The collect stage runs against a stand-in conductor whose cells "roll out" episodes with a fixed
success pattern: it must collect in batches until K pass filter F, stop at the cap with an error
that says the policy is too weak, keep reset seeds of batches apart, and ask the learner for the
first K kept of the round (the real learner's side: tests/learner/test_selection.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest

from autoil.recipe import stages
from autoil.recipe.config import (
    GUIDED_BATCH,
    MAX_BATCHES,
    RecipeConfig,
    RecipeError,
    batch_reset_seed0,
    seed_ranges,
)


@dataclass
class Row:
    round: int
    label: str | None
    env_success: bool


@dataclass
class FakeConductor:
    """The parts of autoil.recipe.conductor.Conductor the collect stage uses."""

    recipe: RecipeConfig
    success_every: int  # rollout j succeeds iff j % success_every == 0 (0: never)
    episodes: list[Row] = field(default_factory=list)
    batches: list[tuple[str, list[int], list[int], int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.state = SimpleNamespace(stages={"train-0": {"version": "v0"}})

    def rows(self, *, source: str, round: int, label: str | None = None):
        out = [r for r in self.episodes if r.round == round]
        if label == "untagged":
            out = [r for r in out if r.label is None]
        return out

    def split(self, n: int) -> list[int]:
        k = self.recipe.actors
        return [n // k + (1 if i < n % k else 0) for i in range(k)]

    def run_cells(
        self,
        stage,
        rnd,
        policy,
        counts,
        progress,
        *,
        source,
        seeds,
        version,
        version_round,
        resets,
        batch=0,
        variant="",
    ):
        assert policy == "learned" and version == "v0" and source == "autonomous"
        assert version_round == rnd - 1  # round i collects with pi_{i-1}
        self.batches.append((stage, counts, seeds, batch))
        for _ in range(sum(counts)):
            j = len(self.rows(source="autonomous", round=rnd))
            ok = bool(self.success_every) and j % self.success_every == 0
            self.episodes.append(Row(rnd, "success" if ok else "failure", ok))
        progress()

    def wait_committed(self, count, want, what, timeout_s=60.0):
        assert count() >= want, what


def test_collects_in_batches_until_k_are_kept():
    r = RecipeConfig(rounds=1, n_autonomous_kept=6, actors=2, resets=False)
    c = FakeConductor(r, success_every=3)  # a third of the rollouts succeed
    rec = stages.collect(c, 1)
    assert rec["kept"] >= 6 and rec["kept_for_training"] == 6
    assert rec["rollouts"] == len(c.episodes) and rec["batches"] == len(c.batches) >= 2
    assert rec["collection_success_rate"] == pytest.approx(rec["kept"] / rec["rollouts"], abs=1e-4)
    # batch 1 assumes half succeed: 12 rollouts for 6; batch 2 sizes by the rate seen (1/3)
    assert [sum(b[1]) for b in c.batches][0] == 12
    assert [b[0] for b in c.batches] == ["collect-1"] + [
        f"collect-1-b{i}" for i in range(1, len(c.batches))
    ]
    # no-reset seeds: each batch starts after the rollouts already taken
    assert c.batches[1][2][0] == c.batches[0][2][0] + 12
    assert stages.train_params(r, 1, "run")["max_autonomous_per_round"] == "6"
    assert "max_autonomous_per_round" not in stages.train_params(r, 0, "run")


def test_filter_all_keeps_every_rollout():
    r = RecipeConfig(rounds=1, n_autonomous_kept=5, actors=1, resets=False, filter="all")
    c = FakeConductor(r, success_every=0)
    rec = stages.collect(c, 1)
    assert rec["kept"] == rec["rollouts"] == 5 and rec["batches"] == 1
    assert rec["tagged_success"] == 0


def test_a_policy_too_weak_stops_at_the_cap():
    r = RecipeConfig(
        rounds=1, n_autonomous_kept=4, max_autonomous_attempts=10, actors=2, resets=False
    )
    c = FakeConductor(r, success_every=0)  # never succeeds
    with pytest.raises(RecipeError, match=r"0 of the 4 kept .* after 10 attempts .* too weak"):
        stages.collect(c, 1)
    assert len(c.episodes) == 10  # the cap, not one rollout more


def test_fixed_attempts_are_unchanged():
    r = RecipeConfig(rounds=1, n_autonomous=7, actors=2, resets=False)
    c = FakeConductor(r, success_every=2)
    rec = stages.collect(c, 1)
    assert rec["rollouts"] == 7 and rec["kept"] == 4 and rec["batches"] == 1


def test_first_k_kept_per_round_is_the_learners_and_the_conductors_rule():
    """A batch overshoots K (6 successes in a batch of 10 for K = 5): the learner trains on the
    first 5 of each round in commit order, and the conductor's check counts the same 5 (the
    study grid's first cell had failed on "trained on 8 episodes, the store lists 9")."""
    from learner.dataset import first_kept_per_round

    rows = [Row(1, "success", True) for _ in range(6)] + [Row(2, "success", True) for _ in range(3)]
    for i, r in enumerate(rows):
        r.env_success = i  # a commit-order marker
    kept = first_kept_per_round(rows, 5)
    assert [r.env_success for r in kept] == [0, 1, 2, 3, 4, 6, 7, 8]
    assert first_kept_per_round(rows, 0) == [] and first_kept_per_round([], 5) == []


def test_first_k_kept_are_chosen_by_seed_not_by_which_cell_committed_first():
    """Issue 40: two local cells race; the K kept rollouts of a round are the K lowest seeds
    among the kept, whatever order the cells committed them in (rows without a seed last)."""
    from types import SimpleNamespace

    from learner.dataset import first_kept_per_round

    def rows(order: list[int | None]) -> list:
        return [SimpleNamespace(round=1, seed=s, trial="", episode_id=f"e{s}") for s in order]

    a = first_kept_per_round(rows([7, 3, 9, 1, None, 5]), 3)
    b = first_kept_per_round(rows([1, 5, None, 9, 3, 7]), 3)
    assert [r.seed for r in a] == [r.seed for r in b] == [1, 3, 5]
    assert [r.seed for r in first_kept_per_round(rows([None, 2]), 2)] == [2, None]


def test_next_batch_sizes():
    assert stages.next_batch(10, 0, 0, 100, 2, last=False) == 20  # first: half assumed
    assert stages.next_batch(10, 20, 2, 100, 2, last=False) == 50  # 1 in 10 seen: 1 in 5 assumed
    assert stages.next_batch(10, 20, 10, 100, 4, last=False) == 20  # rate 1/2, multiple of 4
    assert stages.next_batch(10, 95, 2, 100, 2, last=False) == 5  # within the cap
    assert stages.next_batch(1, 40, 2, 100, 2, last=True) == 60  # the last takes what is left
    assert stages.next_batch(3, 2, 2, 100, 2, last=False, keep_all=True) == 3  # F = all


def test_config_and_seed_layout():
    with pytest.raises(ValueError, match="max_autonomous_attempts must be >= "):
        RecipeConfig(n_autonomous_kept=10, max_autonomous_attempts=5)
    r = RecipeConfig(rounds=2, n_autonomous_kept=30, actors=2, resets=False)
    assert r.attempts_per_round == 300
    spans = {name: (lo, hi) for name, lo, hi in seed_ranges(r)}
    assert spans["autonomous round 1 cell 0"][1] - spans["autonomous round 1 cell 0"][0] == 300
    # reset seeds of a stage's batches: disjoint windows inside the stage's 900,000
    starts = [batch_reset_seed0(1, False, b, 9) for b in range(MAX_BATCHES)]
    assert all(b - a == 100_000 for a, b in zip(starts, starts[1:]))
    assert starts[-1] + 50_000 <= batch_reset_seed0(1, False, 0, 0) + 900_000
    # attempts: a resumed stage draws fresh seeds; the first attempt's are the config's alone
    first = [batch_reset_seed0(1, True, 0, a) for a in range(11)]
    assert first[0] == batch_reset_seed0(1, True, 0, 0) and len(set(first[:10])) == 10
    assert max(first) < first[0] + 50_000 and first[10] == first[0]
    # the round's failure-guided collection: a ninth window, still inside the stage's seeds
    assert starts[-1] + 100_000 == batch_reset_seed0(1, False, GUIDED_BATCH, 9)
    assert (
        batch_reset_seed0(1, False, GUIDED_BATCH, 9) + 50_000
        <= batch_reset_seed0(1, False, 0, 0) + 900_000
    )
    with pytest.raises(ValueError):
        batch_reset_seed0(1, False, GUIDED_BATCH + 1, 0)
    with pytest.raises(ValueError):
        batch_reset_seed0(1, False, 0, -1)
