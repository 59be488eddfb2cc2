"""The report of one ``autoil run``: ``DIR/report.json``, ``DIR/report.md`` and two PNG plots.

``report.json`` (``schema = 1``)::

    {
      "schema": 1, "run_id": str, "task": str, "generated_unix": float,
      "policies": [                        # one per trained policy, by round
        {"round": int, "policy": str, "version": str, "mode": "scratch|finetune|...",
         "algorithm": "diffusion|act|idql",   # A for round 0, B ([policy_b]) after
         "data": {"human": int, "autonomous": int, "autonomous_by_round": {"1": int, ...},
                  "human_ids": [str], "autonomous_ids": [str],
                  "untagged_skipped": int, "untagged_skipped_ids": [str],
                  "error_skipped": int, "error_skipped_ids": [str],  # left out: no usable tag
                  "untagged_skipped_by_learner": int, "error_skipped_by_learner": int},
         "training": {"steps": int, "final_loss": float, "train_s": float, "metrics": {...}},
         "evaluation": {"trials": int, "successes": int, "success_rate": float,
                        "ci95": [lo, hi], "seeds": [first, last], "tag_agreement": float,
                        "success_rule": "any", "horizon": int, "noise_seeds": str,
                        "episode_ids": [str],
                        "stages": {"n": int, stage: int}}}  # null until evaluated; stages:
                                    # trials reaching each of the task's (actors.sim.stages)
      ],
      "collection": [{"round": int, "policy_version": str, "rollouts": int,
                      "tagged_success": int, "env_success": int, "wall_s": float,
                      "kept": int, "kept_for_training": int,
                      "collection_success_rate": float, "batches": int}],
      "effort": {"human_demos": int, "human_demo_s": float,
                 "operator_interventions": int, "operator_s": float,
                 "reset_failures": int, "resets": int,
                 "autonomous_rollouts": int, "autonomous_collection_s": float,
                 "autonomous_robot_s": float, "compute_train_s": float, "compute_eval_s": float,
                 "compute_s": float, "wall_s": float},
      "stages": {name: {"wall_s": float, "started_unix": float, ...}},
      "config": {"recipe": {...}, "policy": {...}, "train": {...}, "data": {...}, "toml": str,
                 "policy_b": {...}, "train_b": {...}}   # the last two with algorithm B only
    }

Every count names its episodes: ``human_ids`` / ``autonomous_ids`` are the exact training set of
a policy (the learner's own count is checked against them), ``*_skipped_ids`` the autonomous
rollouts it left out for want of a usable tag (autoil.results.left_out),
``evaluation.episode_ids`` the rollouts scored (``source = evaluation`` in the store, one per
seed). ``autoil episodes show ID`` opens any of them. Operator figures come from the reset
service's accounting files (``DIR/stages/*/reset_accounting.json``). The strategies' entries
(out-of-distribution evaluation, failure-guided collection, novelty reweighting):
autoil.results.report_strategies.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from autoil.results import left_out, stats
from autoil.results import report_strategies as strategies
from autoil.results.cells import cells_lines, cells_of
from bus import config as cfglib
from policies.algorithms import algorithm_of

SCHEMA = 1


def _or(value: Any) -> str:
    """A report cell: the value, or '-' where an older run did not record it."""
    return "-" if value is None else str(value)


def _gain(value: float | None) -> str:
    return "- (no human time added)" if value is None else f"{value:+.3f}"


def stage_accounting(out: Path) -> dict[str, dict[str, Any]]:
    """{stage: the ``total`` of its reset service's accounting file} (unreadable files left out)."""
    by: dict[str, dict[str, Any]] = {}
    for path in sorted(out.glob("stages/*/reset_accounting.json")):
        try:
            by[path.parent.name] = json.loads(path.read_text()).get("total", {})
        except (OSError, ValueError):
            continue
    return by


def _accounting(by_stage: dict[str, dict[str, Any]]) -> dict[str, float]:
    total: dict[str, float] = {
        "operator_requests": 0,
        "operator_s": 0.0,
        "failures": 0,
        "resets": 0,
    }
    for t in by_stage.values():
        for k in total:
            total[k] += float(t.get(k, 0))
    return total


def build(c: Any) -> dict[str, Any]:
    """The report of conductor ``c`` (its bus must be open: durations come from the store)."""
    st, r = c.state.stages, c.recipe
    policies = []
    for rnd in range(r.rounds + 1):
        tr = st.get(f"train-{rnd}")
        if tr is None:
            continue
        ev = st.get(f"eval-{rnd}")
        m = tr["metrics"]
        policies.append(
            {
                "round": rnd,
                "policy": c.policy_of(rnd),
                "version": tr["version"],
                "mode": tr["mode"],
                "algorithm": algorithm_of(c.experiment_of(rnd).policy),
                "data": {
                    "human": len(tr["human_ids"]),
                    "autonomous": len(tr["autonomous_ids"]),
                    "autonomous_by_round": tr["autonomous_by_round"],
                    "human_ids": tr["human_ids"],
                    "autonomous_ids": tr["autonomous_ids"],
                    **left_out.left_out_of(tr),
                },
                "training": {
                    "steps": tr["steps"],
                    "final_loss": m.get("losses/train"),
                    "train_s": m.get("timing/train_s"),
                    "metrics": m,
                },
                "evaluation": None
                if ev is None
                else {
                    k: ev[k]
                    for k in (
                        "trials",
                        "successes",
                        "success_rate",
                        "ci95",
                        "seeds",
                        "tag_agreement",
                        "episode_ids",
                    )
                }
                | {
                    k: ev.get(k)
                    for k in (
                        "success_rule",
                        "horizon",
                        "noise_seeds",
                        "trial_seeds",
                        "outcomes",
                        "trial_cells",
                        "stages",
                    )
                }
                | ({"variants": v} if (v := strategies.evaluation_variants(ev)) else {}),
            }
        )
    collection = [
        {
            "round": i,
            **{
                k: st[f"collect-{i}"][k]
                for k in ("policy_version", "rollouts", "tagged_success", "env_success", "wall_s")
            },
            **{
                k: st[f"collect-{i}"].get(k)
                for k in ("kept", "kept_for_training", "collection_success_rate", "batches")
            },
        }
        for i in range(1, r.rounds + 1)
        if f"collect-{i}" in st
    ]
    auto_rows = c.rows(source="autonomous", collection=None)
    by_stage = stage_accounting(c.out)
    acct = _accounting(by_stage)
    train_s = sum(float(p["training"]["train_s"] or 0) for p in policies)
    eval_s = sum(st[s]["wall_s"] for s in st if s.startswith("eval-"))
    effort = {
        "human_demos": st.get("human", {}).get("episodes", 0),
        "human_demo_s": st.get("human", {}).get("operator_s", 0.0),
        "operator_interventions": int(acct["operator_requests"]),
        "operator_s": round(acct["operator_s"], 2),
        "reset_failures": int(acct["failures"]),
        "resets": int(acct["resets"]),
        "autonomous_rollouts": len(auto_rows),
        "autonomous_collection_s": round(sum(x["wall_s"] for x in collection), 2),
        "autonomous_robot_s": round(
            sum(max(0, x.ended_unix_ns - x.started_unix_ns) for x in auto_rows) / 1e9, 2
        ),
        "compute_train_s": round(train_s, 2),
        "compute_eval_s": round(eval_s, 2),
        "compute_s": round(train_s + eval_s, 2),
        "wall_s": round(sum(v["wall_s"] for v in st.values()), 2),
    }
    extra = strategies.build(st, r.rounds)
    human_s, guided_s = round_human_s(by_stage), strategies.guided_human_s(extra)
    for rnd, secs in guided_s.items():
        human_s[rnd] = human_s.get(rnd, 0.0) + secs
    effort["guided_human_demo_s"] = round(sum(guided_s.values()), 2)
    return {
        "schema": SCHEMA,
        "run_id": c.state.run_id,
        "warnings": list(c.warnings),
        "cells": cells_of(c),
        "task": r.task,
        "generated_unix": time.time(),
        "policies": policies,
        "collection": collection,
        **extra,
        "comparisons": comparisons(policies, human_s) + strategies.variant_comparisons(policies),
        "effort": effort,
        "stages": {k: {kk: v[kk] for kk in ("wall_s", "started_unix")} for k, v in st.items()},
        "config": {
            "recipe": cfglib.to_plain(r),
            **{k: cfglib.to_plain(getattr(c.experiment, k)) for k in ("policy", "train", "data")},
            **(
                {
                    "policy_b": cfglib.to_plain(c.experiment_b.policy),
                    "train_b": cfglib.to_plain(c.experiment_b.train),
                }
                if c.experiment_b
                else {}
            ),
            "toml": c.config_path.read_text(),
        },
    }


def round_human_s(by_stage: dict[str, dict[str, Any]]) -> dict[int, float]:
    """Operator seconds spent by each round's collections (its reset services' accounting: the
    interventions a person made so the rollouts could go on; the ordinary and the
    failure-guided collection), by round."""
    out: dict[int, float] = {}
    for stage, t in by_stage.items():
        kind, _, rest = stage.partition("-")
        if kind in ("collect", "guide"):  # a collection's batches: collect-1, collect-1-b1
            rnd = int(rest.split("-")[0])
            out[rnd] = out.get(rnd, 0.0) + float(t.get("operator_s", 0.0))
    return out


def outcomes(ev: dict[str, Any] | None) -> dict[int, bool] | None:
    """{trial seed: success} of an evaluation record; None where there is none or it predates
    per-trial outcomes."""
    if not ev or ev.get("outcomes") is None:
        return None
    return dict(zip(ev["trial_seeds"], map(bool, ev["outcomes"])))


def comparisons(
    policies: list[dict[str, Any]], human_s: dict[int, float] | None = None
) -> list[dict[str, Any]]:
    """Each round against round 0 (human data only) and against the round before it, paired on
    the evaluation seeds both share (autoil/results/stats.py), with the human effort the later one
    added (``human_s``: operator seconds of each round's collection) and the success gained per
    human-minute of it (None where no human time was added)."""
    human_s = human_s or {}

    out = []
    for i, p in enumerate(policies[1:], start=1):
        for q in [policies[0]] + ([policies[i - 1]] if i > 1 else []):
            first, second = outcomes(q["evaluation"]), outcomes(p["evaluation"])
            name = f"round {p['round']} vs round {q['round']}"
            if first is None or second is None:
                out.append({"name": name, "error": "no per-trial outcomes recorded"})
                continue
            cmp = stats.compare(
                first, second, first_name=f"round {q['round']}", second_name=f"round {p['round']}"
            )
            added = sum(human_s.get(r, 0.0) for r in range(q["round"] + 1, p["round"] + 1))
            out.append(
                {
                    "name": name,
                    **cmp,
                    "added_human_s": round(added, 2),
                    "gain_per_human_minute": round(cmp["difference"] / (added / 60), 4)
                    if added > 0
                    else None,
                }
            )
    return out


def stage_lines(rep: dict[str, Any]) -> list[str]:
    """The task's stages reached by each evaluated policy (actors.sim.stages), or nothing."""
    rows = [
        (p, p["evaluation"]["stages"])
        for p in rep["policies"]
        if p["evaluation"] and p["evaluation"].get("stages")
    ]
    if not rows:
        return []
    names = [k for k in rows[0][1] if k != "n"]
    lines = [
        "## Stages reached",
        "",
        "How far each policy got in its evaluation trials (from the simulator at every step; "
        "the last stage is success):",
        "",
        "| policy | trials | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for p, st in rows:
        n = st["n"]
        cells = [f"{st.get(k, 0)}/{n} ({st.get(k, 0) / n:.2f})" if n else "-" for k in names]
        lines.append(f"| `{p['version']}` | {n} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def training_lines(rep: dict[str, Any]) -> list[str]:
    """The loss curve of every policy (mean loss per tenth of its steps) and what training
    applied on its machine: whether the loss has flattened is read here."""
    lines = [
        "## Training",
        "",
        "Mean training loss per tenth of the gradient steps (level last "
        'tenths: the loss had flattened; "last / 5th tenth" near 1: the second half of '
        "training changed it little), and what the learner applied.",
        "",
        "| policy | steps | loss, tenths 1-10 | last / 5th tenth | bf16 | compiled | threads |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in rep["policies"]:
        m = p["training"]["metrics"]
        tenths = [m.get(f"losses/tenth_{i}") for i in range(1, 11)]
        curve = " ".join("-" if x is None else f"{x:.3f}" for x in tenths)
        ratio = "-" if None in (tenths[9], tenths[4]) else f"{tenths[9] / tenths[4]:.2f}"
        flags = [
            "-" if m.get(k) is None else ("yes" if m[k] else "no")
            for k in ("train/bf16", "train/compiled")
        ]
        threads = "-" if m.get("train/threads") is None else f"{m['train/threads']:.0f}"
        lines.append(
            f"| `{p['version']}` | {p['training']['steps']} | {curve} | {ratio} | "
            f"{flags[0]} | {flags[1]} | {threads} |"
        )
    return [*lines, ""]


def markdown(rep: dict[str, Any]) -> str:
    e = rep["effort"]
    lines = [
        f"# autoil run `{rep['run_id']}` — {rep['task']}",
        "",
        "| policy | round | mode | human demos | autonomous (kept, by round) | success rate "
        "[95% CI] | trials | algorithm | left out: untagged, error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in rep["policies"]:
        ev, d = p["evaluation"], p["data"]
        by = ", ".join(f"r{k}: {v}" for k, v in d["autonomous_by_round"].items()) or "-"
        rate = (
            "not evaluated"
            if ev is None
            else (f"**{ev['success_rate']:.2f}** [{ev['ci95'][0]:.2f}, {ev['ci95'][1]:.2f}]")
        )
        trials = "-" if ev is None else f"{ev['successes']}/{ev['trials']}"
        lines.append(
            f"| `{p['version']}` | {p['round']} | {p['mode']} | {d['human']} | "
            f"{d['autonomous']} ({by}) | {rate} | {trials} | "
            f"{p.get('algorithm', 'diffusion')} | {left_out.cell(d)} |"
        )
    protocol = next((p["evaluation"] for p in rep["policies"] if p["evaluation"]), None) or {}
    lines += [
        "",
        "Success: the simulator's ground truth on seeded trials (the same starts and "
        "sampling-noise seeds for every policy), scored by rule "
        f"`{protocol.get('success_rule')}` within a horizon of {protocol.get('horizon')} "
        "steps; interval: Wilson 95%. Autonomous data: rollouts kept by filter "
        f"`{rep['config']['recipe']['filter']}` (the success service's tags), collected under "
        f"success rule `{rep['config']['recipe'].get('success_rule', 'final')}`.",
        "",
        *left_out.lines(rep["policies"]),
    ]
    if rep.get("comparisons"):
        lines += [
            "## Paired comparison",
            "",
            "Every policy ran the same seeded trials, so each pair of policies is compared "
            "seed by seed: the difference in success rate with its 95% interval (Newcombe's "
            "paired score interval) and the exact McNemar test; the human effort the later "
            "policy's data added (operator seconds of its rounds' collection) and the success "
            "it gained per human-minute.",
            "",
            "| comparison | pairs | both / only later / only earlier / neither | "
            "difference [95% CI] | McNemar p | verdict | human s added | gain per "
            "human-minute |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for x in rep["comparisons"]:
            if "error" in x:
                lines.append(f"| {x['name']} | - | - | - | - | {x['error']} |")
                continue
            t = x["table"]
            lines.append(
                f"| {x['name']} | {x['pairs']} | {t['both']} / {t['only_second']} / "
                f"{t['only_first']} / {t['neither']} | **{x['difference']:+.2f}** "
                f"[{x['ci95'][0]:+.2f}, {x['ci95'][1]:+.2f}] | {x['mcnemar_p']:.3g} | "
                f"{x['verdict']} | {x.get('added_human_s', '-')} | "
                f"{_gain(x.get('gain_per_human_minute'))} |"
            )
        lines += [""] + [f"- {stats.sentence(x)}." for x in rep["comparisons"] if "error" not in x]
        lines.append("")
    if rep["collection"]:
        lines += [
            "## Autonomous collection",
            "",
            "| round | policy | attempts | tagged success | kept by F (trained on) | "
            "collection rate | env success | batches | wall s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {x['round']} | `{x['policy_version']}` | {x['rollouts']} | "
            f"{x['tagged_success']} | {_or(x.get('kept'))} "
            f"({_or(x.get('kept_for_training'))}) | {_or(x.get('collection_success_rate'))} "
            f"| {x['env_success']} | {_or(x.get('batches'))} | {x['wall_s']:.0f} |"
            for x in rep["collection"]
        ]
        lines.append("")
    lines += strategies.markdown_lines(rep) + stage_lines(rep) + training_lines(rep)
    lines += cells_lines(rep)
    lines += [f"**Warning:** {w}" for w in rep.get("warnings", [])]
    lines += [
        "## Effort",
        "",
        "| | |",
        "|---|---|",
        f"| human demonstrations | {e['human_demos']} ({e['human_demo_s']:.0f} operator s) |",
        *strategies.effort_lines(rep),
        f"| operator interventions (resets) | {e['operator_interventions']} "
        f"({e['operator_s']:.0f} s) |",
        f"| resets / failed reset attempts | {e['resets']} / {e['reset_failures']} |",
        f"| autonomous rollouts | {e['autonomous_rollouts']} ({e['autonomous_robot_s']:.0f} "
        f"robot s; collection stages {e['autonomous_collection_s']:.0f} s) |",
        f"| compute | train {e['compute_train_s']:.0f} s, eval {e['compute_eval_s']:.0f} s |",
        f"| wall time of all stages | {e['wall_s']:.0f} s |",
        "",
        "## Stages",
        "",
        "| stage | wall s |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v['wall_s']:.1f} |" for k, v in rep["stages"].items()]
    lines += [
        "",
        "## Configuration",
        "",
        "Every setting the learner and the recipe read, defaults included (the TOML as "
        "written is in `report.json`):",
        "",
    ]
    for table in ("recipe", "policy", "train", "data", "policy_b", "train_b"):
        if table not in rep["config"]:
            continue  # no algorithm B
        values = ", ".join(f"{k} = {json.dumps(v)}" for k, v in rep["config"][table].items())
        lines.append(f"- `[{table}]` {values}")
    lines += [
        "",
        "![success per round](success_per_round.png) ![data per round](data_per_round.png)",
        "",
        "Every figure traces to episodes: `report.json` lists the ids (`autoil episodes show "
        "ID --root store`).",
        "",
    ]
    return "\n".join(lines)


def plots(rep: dict[str, Any], out: Path) -> list[Path]:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pol = rep["policies"]
    paths = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ev = [p for p in pol if p["evaluation"]]
    if ev:
        x = [p["round"] for p in ev]
        y = [p["evaluation"]["success_rate"] for p in ev]
        lo = [y_ - p["evaluation"]["ci95"][0] for y_, p in zip(y, ev)]
        hi = [p["evaluation"]["ci95"][1] - y_ for y_, p in zip(y, ev)]
        ax.errorbar(x, y, yerr=[lo, hi], fmt="o-", capsize=4)
        for xi, yi, p in zip(x, y, ev):
            ax.annotate(
                f"{p['evaluation']['successes']}/{p['evaluation']['trials']}",
                (xi, yi),
                textcoords="offset points",
                xytext=(6, 6),
                fontsize=8,
            )
    ax.set(
        xlabel="round",
        ylabel="success rate (95% CI)",
        ylim=(0, 1.05),
        title=f"{rep['task']}: success per round",
    )
    ax.set_xticks([p["round"] for p in pol] or [0])
    fig.tight_layout()
    paths.append(out / "success_per_round.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    x = [p["round"] for p in pol]
    human = [p["data"]["human"] for p in pol]
    auto = [p["data"]["autonomous"] for p in pol]
    ax.bar(x, human, label="human demonstrations")
    ax.bar(x, auto, bottom=human, label="autonomous (kept)")
    ax.set(xlabel="round", ylabel="training episodes", title="data per round")
    ax.set_xticks(x or [0])
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "data_per_round.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def store_figures(root: Path, out: Path, task: str) -> list[Path]:
    """The study's qualitative figures from a local store (``autoil plot``): initial object
    positions of human demos vs autonomous rollouts, end-effector paths per source."""
    from autoil.results.figures import load_samples, plot_initial_states, plot_trajectories

    samples = load_samples(root, task)
    if not samples:
        return []
    return [
        plot_initial_states(samples, out / "initial_states.png", failures=True),
        plot_trajectories(samples, out / "trajectories.png"),
    ]


def write(rep: dict[str, Any], out: Path, store_root: Path | None = None) -> list[Path]:
    """Write report.json, report.md and the plots into ``out`` (with the figures of a local
    ``store_root``); returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json", out / "report.md"]
    figures = plots(rep, out) + strategies.novelty_figures(rep, out)
    tmp = paths[0].with_suffix(".tmp")
    tmp.write_text(json.dumps(rep, indent=1))
    os.replace(tmp, paths[0])
    if store_root is not None and store_root.is_dir():
        figures += store_figures(store_root, out, rep["task"])
    text = markdown(rep)
    if any(f.name == "initial_states.png" for f in figures):
        text += (
            "\n![initial states](initial_states.png)\n\n![end-effector paths](trajectories.png)\n"
        )
    paths[1].write_text(text)
    return paths + figures
