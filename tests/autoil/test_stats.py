"""Paired comparison of two policies on the same seeds (autoil/results/stats.py): the interval
covers the true difference about 95 % of the time, mirrors when the policies swap, and the verdict
follows it."""

from __future__ import annotations

import numpy as np
import pytest

from autoil.results.stats import compare, mcnemar_exact_p, paired_difference_ci, sentence


@pytest.mark.parametrize(
    "cells,n",
    [
        ((0.25, 0.2, 0.05, 0.5), 100),
        ((0.4, 0.1, 0.1, 0.4), 50),
        ((0.05, 0.1, 0.02, 0.83), 200),
        ((0.6, 0.0, 0.0, 0.4), 60),
    ],
)
def test_interval_covers_the_true_difference_about_95_percent(
    cells: tuple[float, ...], n: int
) -> None:
    """cells: P(both succeed), P(only the second), P(only the first), P(neither)."""
    rng = np.random.default_rng(7)
    truth = cells[1] - cells[2]
    tables = rng.multinomial(n, cells, size=3000)
    hits = 0
    for a, b, c, d in tables:
        lo, hi = paired_difference_ci(int(a), int(b), int(c), int(d))
        hits += lo <= truth <= hi
    if cells[1] == cells[2] == 0:  # no discordant pair can occur: every interval holds 0
        assert hits == len(tables)
    else:  # measured 0.945, 0.957, 0.956: near nominal, neither too narrow nor too wide
        assert 0.93 <= hits / len(tables) <= 0.975, hits / len(tables)


def test_swapping_the_policies_mirrors_everything() -> None:
    lo, hi = paired_difference_ci(20, 9, 3, 18)
    lo2, hi2 = paired_difference_ci(20, 3, 9, 18)
    assert lo2 == pytest.approx(-hi) and hi2 == pytest.approx(-lo)
    assert lo < (9 - 3) / 50 < hi
    assert mcnemar_exact_p(9, 3) == mcnemar_exact_p(3, 9)


def test_verdicts_follow_the_interval() -> None:
    seeds = range(100)
    base = {s: s % 2 == 0 for s in seeds}  # 50/100
    same = compare(base, dict(base))
    assert same["difference"] == 0 and same["verdict"] == "cannot be told apart"
    assert same["mcnemar_p"] == 1.0 and same["ci95"][0] < 0 < same["ci95"][1]
    better = compare(
        base, {s: base[s] or s % 4 == 1 for s in seeds}, first_name="round 0", second_name="round 1"
    )
    assert better["table"]["only_second"] == 25 and better["table"]["only_first"] == 0
    assert better["verdict"] == "helped" and better["mcnemar_p"] < 1e-6
    assert better["mcnemar_p"] == pytest.approx(2 / 2**25, rel=1e-3)  # tiny, but not rounded to 0
    assert "p = 5.96e-08" in sentence(better)
    assert "round 1 did better than round 0" in sentence(better) and "+0.250" in sentence(better)
    worse = compare({s: base[s] or s % 4 == 1 for s in seeds}, base)
    assert worse["verdict"] == "hurt" and worse["ci95"][1] < 0
    small = compare({0: True, 1: False}, {0: False, 1: True})
    assert small["verdict"] == "cannot be told apart" and small["pairs"] == 2


def test_only_shared_seeds_pair_and_none_shared_is_an_error() -> None:
    got = compare({1: True, 2: False, 3: True}, {2: True, 3: True, 4: False})
    assert got["pairs"] == 2 and got["unpaired_seeds"] == 2
    with pytest.raises(ValueError, match="share no evaluation seed"):
        compare({1: True}, {2: True})


def _policy(rnd: int, outcomes: list[int] | None) -> dict:
    ev = (
        None
        if outcomes is None
        else {"trial_seeds": list(range(500, 500 + len(outcomes))), "outcomes": outcomes}
    )
    return {"round": rnd, "evaluation": ev}


def test_the_report_pairs_each_round_with_round_0_and_the_one_before() -> None:
    from autoil.results.report import comparisons

    r0 = [1, 0] * 50
    r1 = [1, 1] * 50  # solves every seed round 0 missed
    r2 = [1, 0] * 50
    got = comparisons([_policy(0, r0), _policy(1, r1), _policy(2, r2)])
    assert [x["name"] for x in got] == [
        "round 1 vs round 0",
        "round 2 vs round 0",
        "round 2 vs round 1",
    ]
    assert [x["verdict"] for x in got] == ["helped", "cannot be told apart", "hurt"]
    assert got[0]["table"] == {"both": 50, "only_second": 50, "only_first": 0, "neither": 0}
    assert [x["added_human_s"] for x in got] == [0.0, 0.0, 0.0]
    assert all(x["gain_per_human_minute"] is None for x in got)  # no human time: no rate
    # 30 operator s in round 1's collection, 90 in round 2's
    paid = comparisons([_policy(0, r0), _policy(1, r1), _policy(2, r2)], {1: 30.0, 2: 90.0})
    assert [x["added_human_s"] for x in paid] == [30.0, 120.0, 90.0]
    assert paid[0]["gain_per_human_minute"] == pytest.approx(0.5 / 0.5)  # +0.5 in half a minute
    assert paid[2]["gain_per_human_minute"] == pytest.approx(-0.5 / 1.5, abs=1e-4)
    old = comparisons([_policy(0, None), _policy(1, r1)])  # a state.json from before outcomes
    assert old == [{"name": "round 1 vs round 0", "error": "no per-trial outcomes recorded"}]
