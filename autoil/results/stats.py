"""Paired comparison of two policies evaluated on the same seeded trials.

Two policies run on the same n seeds give n pairs of outcomes. What the pairs say about the
difference in success rate is in the discordant ones: ``b`` seeds where only the second policy
succeeded, ``c`` where only the first did. The difference is ``(b - c) / n``; its 95 % interval is
Newcombe's hybrid score interval for paired proportions (his method 10, Statistics in Medicine
17:2635, 1998), built from the two Wilson intervals and the correlation of the pairs (with his
continuity correction of the correlation), and the test
is the exact McNemar test (``b`` out of ``b + c`` against one half). The verdict reads the interval:
above zero the second policy helped, below it hurt, across it the two cannot be told apart.
"""

from __future__ import annotations

import math
from typing import Any


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (trials >= 1)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: P(as or more unbalanced than b : c | b + c discordant)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def resolved(lo: float, hi: float) -> bool:
    """The one rule for "resolved", in code and in docs/STUDY.md alike: the difference's 95 %
    interval excludes 0 (not a p-value threshold: Newcombe's interval and McNemar's exact test
    can disagree at the edge). tests/autoil/test_study_doc.py holds the docs to it."""
    return lo > 0 or hi < 0


EQUIVALENCE_MARGIN = 0.10
"""The margin of "no effect" claims over training seeds (TOST): a difference equivalent to 0
within +-0.10 success rate."""


def mean_t_interval(xs: list[float], level: float = 0.95) -> tuple[float, float, float] | None:
    """(mean, lo, hi): the mean of ``xs`` (e.g. one setting's rates over training seeds) with its
    two-sided Student-t interval; None with fewer than 2 values (no spread to judge by)."""
    from scipy.stats import t

    n = len(xs)
    if n < 2:
        return None
    mean = math.fsum(xs) / n
    sd = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def tost_p(diffs: list[float], margin: float = EQUIVALENCE_MARGIN) -> float | None:
    """The two one-sided tests' p-value that the mean of ``diffs`` (paired per-seed differences)
    lies inside (-margin, +margin): small means "equivalent within the margin"; None with fewer
    than 2 differences. With no spread at all: 0 inside the margin, 1 outside."""
    from scipy.stats import t

    n = len(diffs)
    if n < 2:
        return None
    mean = math.fsum(diffs) / n
    sd = math.sqrt(math.fsum((x - mean) ** 2 for x in diffs) / (n - 1))
    if sd == 0:
        return 0.0 if abs(mean) < margin else 1.0
    se = sd / math.sqrt(n)
    p_low = 1.0 - float(t.cdf((mean + margin) / se, n - 1))  # H0: mean <= -margin
    p_high = float(t.cdf((mean - margin) / se, n - 1))  # H0: mean >= +margin
    return max(p_low, p_high)


def over_seeds_verdict(diffs: list[float], margin: float = EQUIVALENCE_MARGIN) -> str:
    """What per-seed paired differences support: ``differ`` (the mean's t-interval excludes 0),
    ``equivalent`` (TOST at ``margin``, p < 0.05), else ``not resolved`` — never "no effect"
    from an interval that merely contains 0."""
    ci = mean_t_interval(diffs)
    if ci is not None and resolved(ci[1], ci[2]):
        return "differ"
    p = tost_p(diffs, margin)
    return "equivalent" if p is not None and p < 0.05 else "not resolved"


def paired_difference_ci(a: int, b: int, c: int, d: int, z: float = 1.96) -> tuple[float, float]:
    """95 % interval of p2 - p1 from the 2x2 table of pairs (Newcombe, method 10).

    a: both succeeded, b: only the second, c: only the first, d: neither."""
    n = a + b + c + d
    if n <= 0:
        raise ValueError("no paired trials")
    p2, p1 = (a + b) / n, (a + c) / n
    l2, u2 = wilson_interval(a + b, n, z)
    l1, u1 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    cross = a * d - b * c  # Newcombe's continuity-corrected numerator of the correlation phi
    cross = cross - n / 2 if cross > n / 2 else min(cross, 0)
    phi = cross / math.sqrt(margins) if margins else 0.0
    diff = p2 - p1
    lower = math.sqrt(max(0.0, (p2 - l2) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1) ** 2))
    upper = math.sqrt(max(0.0, (u2 - p2) ** 2 - 2 * phi * (u2 - p2) * (p1 - l1) + (p1 - l1) ** 2))
    return (max(-1.0, diff - lower), min(1.0, diff + upper))


def compare(
    first: dict[int, bool],
    second: dict[int, bool],
    *,
    first_name: str = "first",
    second_name: str = "second",
) -> dict[str, Any]:
    """``second`` against ``first`` on the seeds both were evaluated on ({seed: success})."""
    seeds = sorted(set(first) & set(second))
    if not seeds:
        raise ValueError(f"{first_name} and {second_name} share no evaluation seed: no pairs")
    a = sum(first[s] and second[s] for s in seeds)
    b = sum(second[s] and not first[s] for s in seeds)
    c = sum(first[s] and not second[s] for s in seeds)
    d = len(seeds) - a - b - c
    lo, hi = paired_difference_ci(a, b, c, d)
    verdict = ("helped" if lo > 0 else "hurt") if resolved(lo, hi) else "cannot be told apart"
    return {
        "pairs": len(seeds),
        "first": first_name,
        "second": second_name,
        "table": {"both": a, "only_second": b, "only_first": c, "neither": d},
        "difference": (b - c) / len(seeds),
        "ci95": [round(lo, 4), round(hi, 4)],
        "mcnemar_p": float(f"{mcnemar_exact_p(b, c):.3g}"),
        "verdict": verdict,  # 3 digits, not 6 places
        "method": "Newcombe hybrid score interval (paired); exact McNemar test",
        "unpaired_seeds": len(set(first) ^ set(second)),
    }


def sentence(cmp: dict[str, Any]) -> str:
    """The comparison in words, with its numbers."""
    lo, hi = cmp["ci95"]
    t = cmp["table"]
    what = {
        "helped": f"{cmp['second']} did better than {cmp['first']}",
        "hurt": f"{cmp['second']} did worse than {cmp['first']}",
        "cannot be told apart": f"{cmp['second']} and {cmp['first']} cannot be told apart",
    }
    return (
        f"{what[cmp['verdict']]}: paired difference {cmp['difference']:+.3f} "
        f"[{lo:+.3f}, {hi:+.3f}] on {cmp['pairs']} shared seeds ({t['only_second']} seeds "
        f"only {cmp['second']} solved, {t['only_first']} only {cmp['first']}; exact McNemar "
        f"p = {cmp['mcnemar_p']:.3g})"
    )
