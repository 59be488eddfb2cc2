"""The strategies' part of a run's report (autoil.results.report): out-of-distribution evaluation,
failure-guided collection and novelty reweighting.

``report.json`` gains, where the run used them:

* ``policies[i].evaluation.variants``: {variant spec: {"trials", "successes", "success_rate",
  "ci95", "initial_states", "trial_seeds", "outcomes"}} — the same seeded trials from each
  ``recipe.eval_variants`` variant; ``comparisons`` then also pairs every round with round 0 on
  each variant (``"variant": spec``);
* ``guided``: one record per round of ``recipe.guided`` (mode, episodes, kept, the failed
  rollouts targeted, every episode's reset target, human seconds);
* ``novelty``: one record per round of ``recipe.novelty`` (the ensemble's versions and training
  seeds, and the learner's ``novelty/*`` figures: windows scored, mean / max novelty, effective
  sample size of the weights; ``figure``: ``novelty_round_<i>.png``, the histograms of the
  scores and weights, when the learner's work directory is local).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from autoil.results import stats

VARIANT_KEYS = (
    "trials",
    "successes",
    "success_rate",
    "ci95",
    "initial_states",
    "trial_seeds",
    "outcomes",
)


def evaluation_variants(ev: dict[str, Any] | None) -> dict[str, Any] | None:
    """The report's view of an evaluation record's ``variants`` (None: none evaluated)."""
    if not ev or not ev.get("variants"):
        return None
    return {spec: {k: v.get(k) for k in VARIANT_KEYS} for spec, v in ev["variants"].items()}


def variant_comparisons(policies: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every later round against round 0 on each variant's trials, paired by seed."""
    if not policies or not (base := (policies[0].get("evaluation") or {}).get("variants")):
        return []
    out = []
    for p in policies[1:]:
        for spec, b in base.items():
            v = ((p.get("evaluation") or {}).get("variants") or {}).get(spec)
            if v is None or v.get("outcomes") is None or b.get("outcomes") is None:
                continue
            first = dict(zip(b["trial_seeds"], map(bool, b["outcomes"])))
            second = dict(zip(v["trial_seeds"], map(bool, v["outcomes"])))
            cmp = stats.compare(
                first,
                second,
                first_name=f"round 0 on {spec}",
                second_name=f"round {p['round']} on {spec}",
            )
            # human effort is the in-distribution row's: the same policies, the same data
            out.append({"name": f"round {p['round']} vs round 0 on {spec}", "variant": spec, **cmp})
    return out


def build(st: dict[str, dict[str, Any]], rounds: int) -> dict[str, Any]:
    """The ``guided`` and ``novelty`` entries of the report from the run's stage records."""
    guided = [{"round": i, **st[f"guide-{i}"]} for i in range(1, rounds + 1) if f"guide-{i}" in st]
    novelty = []
    for i in range(1, rounds + 1):
        if f"ensemble-{i}" not in st:
            continue
        m = st.get(f"train-{i}", {}).get("metrics", {})
        novelty.append(
            {
                "round": i,
                **st[f"ensemble-{i}"],
                **{k: v for k, v in m.items() if k.startswith("novelty/")},
            }
        )
    return {k: v for k, v in (("guided", guided), ("novelty", novelty)) if v}


def guided_human_s(rep: dict[str, Any]) -> dict[int, float]:
    """Demonstration seconds each round's failure-guided human collection added, by round."""
    return {g["round"]: float(g.get("operator_s", 0.0)) for g in rep.get("guided", [])}


def effort_lines(rep: dict[str, Any]) -> list[str]:
    """Rows of the report's effort table for the human demonstrations a failure-guided
    collection added (none without one)."""
    human = [g for g in rep.get("guided", []) if g["source"] == "human"]
    if not human:
        return []
    n, secs = sum(g["episodes"] for g in human), sum(g["operator_s"] for g in human)
    return [f"| failure-guided human demonstrations | {n} ({secs:.0f} operator s) |"]


def markdown_lines(rep: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    with_variants = [p for p in rep["policies"] if evaluation_variants(p["evaluation"])]
    if with_variants:
        specs = list(with_variants[0]["evaluation"]["variants"])
        lines += [
            "## In and out of distribution",
            "",
            "Every policy on the same seeded trials from rho_0 and from each variant "
            "(actors.sim.variants; rate [Wilson 95%], successes/trials):",
            "",
            "| policy | round | rho_0 | " + " | ".join(f"`{s}`" for s in specs) + " |",
            "|---|---|---|" + "---|" * len(specs),
        ]
        for p in with_variants:
            ev = p["evaluation"]
            cells = [_rate(ev)] + [_rate(ev["variants"].get(s)) for s in specs]
            lines.append(f"| `{p['version']}` | {p['round']} | " + " | ".join(cells) + " |")
        lines.append("")
    if rep.get("guided"):
        radii = {g.get("radius_m") for g in rep["guided"] if g["targets"]}
        how = [
            "Targeted starts: "
            + (
                "restored exactly, seeds included (a rollout replays the failure it came from)"
                if r == 0
                else f"drawn near the failed starts: fresh seeds, objects within {r:g} m of "
                "their failed poses"
                if r is not None
                else "restored (recorded before the near-failure radius)"
            )
            + " (recipe.guided_radius_m)."
            for r in sorted(radii, key=lambda x: -1 if x is None else x)
        ]
        lines += [
            "## Failure-guided collection",
            "",
            *([*how, ""] if how else []),
            "| round | mode | episodes | successful | kept | failed starts targeted | "
            "episodes from a targeted start | human s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for g in rep["guided"]:
            starts = {f"ep-{t}" for t in g["targets"]}
            hit = sum(
                isinstance(t, str) and (t in starts or t.split("-near-")[0] in starts)
                for t in g["reset_targets"].values()
            )
            lines.append(
                f"| {g['round']} | {g['mode']} | {g['episodes']} | {g['env_success']} | "
                f"{g['kept']} | {len(g['targets'])} | {hit} | {g['operator_s']:.0f} |"
            )
        lines.append("")
    if rep.get("novelty"):
        evals = {p["round"]: p["evaluation"] for p in rep["policies"]}
        lines += [
            "## Novelty reweighting",
            "",
            "The ensemble (pi_{i-1} and its siblings: same data, other training seeds) "
            "scores round i's autonomous windows; weights exp(novelty / beta), mean 1. "
            "Effective sample size (ESS) of the weights beside the windows weighted, and "
            "the round's success:",
            "",
            "| round | members (train seeds) | kind | beta | windows | mean / max novelty | "
            "ESS (fraction) | success rate |",
            "|" + "---|" * 8,
        ]
        for n in rep["novelty"]:
            lines.append(
                f"| {n['round']} | {n['members']} ({', '.join(map(str, n['train_seeds']))}) | "
                f"{n['kind']} | {n['beta']:g} | {n.get('novelty/windows', 0):.0f} | "
                f"{n.get('novelty/mean', 0):.4g} / {n.get('novelty/max', 0):.4g} | "
                f"{n.get('novelty/ess', 0):.1f} ({n.get('novelty/ess_fraction', 0):.2f}) | "
                f"{_rate(evals.get(n['round']))} |"
            )
        lines.append("")
        from learner.novelty import COLLAPSED_ESS_FRACTION, collapse_advice  # (torch: novelty runs)

        for n in rep["novelty"]:
            if n.get("novelty/ess_fraction", 1.0) < COLLAPSED_ESS_FRACTION:
                lines += [
                    f"**Round {n['round']}'s weights collapsed**: an effective sample size "
                    f"of {n.get('novelty/ess', 0):.1f} of {n.get('novelty/windows', 0):.0f} "
                    f"windows, so a few windows stand for all the autonomous data: "
                    f"{collapse_advice({'novelty/beta': n['beta'], **n})} (`[novelty] "
                    "beta`).",
                    "",
                ]
        if any(n.get("figure") for n in rep["novelty"]):
            lines += [
                f"![novelty round {n['round']}]({n['figure']})"
                for n in rep["novelty"]
                if n.get("figure")
            ] + [""]
    return lines


def novelty_figures(rep: dict[str, Any], out: Path) -> list[Path]:
    """Per novelty round, a histogram of the scores and the weights of its autonomous windows
    from the learner's ``novelty.npz`` (an embedded run's ``DIR/learner``; none with
    ``--connect``); each round's record names its figure (``figure``)."""
    paths = []
    for n in rep.get("novelty", []):
        rnd = n["round"]
        found = sorted((out / "learner").glob(f"round-{rnd}-*train-{rnd}-*/novelty.npz"))
        if not found:
            continue
        import matplotlib.pyplot as plt

        data = np.load(found[-1])
        fig, axes = plt.subplots(1, 2, figsize=(8, 3))
        axes[0].hist(data["novelty"], bins=40)
        axes[0].set(xlabel=f"{n['kind']} novelty", ylabel="autonomous windows")
        axes[1].hist(data["weight"], bins=40)
        axes[1].set(xlabel=f"weight exp(novelty / {n['beta']:g}), mean 1", ylabel="windows")
        fig.suptitle(
            f"round {n['round']}: ESS {n.get('novelty/ess', 0):.0f} of "
            f"{n.get('novelty/windows', 0):.0f} windows",
            fontsize=9,
        )
        fig.tight_layout()
        paths.append(out / f"novelty_round_{n['round']}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
        n["figure"] = paths[-1].name
    return paths


def _rate(ev: dict[str, Any] | None) -> str:
    if not ev:
        return "-"
    return (
        f"**{ev['success_rate']:.2f}** [{ev['ci95'][0]:.2f}, {ev['ci95'][1]:.2f}] "
        f"{ev['successes']}/{ev['trials']}"
    )
