"""A grid's tables and figures: ``DIR/results.md``, ``DIR/results.json``, ``DIR/success.png``.

Built from ``DIR/experiment.json`` and each cell's ``report.json`` alone (``autoil experiment
report DIR`` rebuilds them). Per cell: the final round's policy on its seeded evaluation trials
(successes / n with the 95 % Wilson interval), round 0's, the paired difference of the final
round to the cell's own round 0 (the row's N_A = 0 policy, on the same seeds), the paired
difference to the baseline cell on the trials both ran (the same seeds: every cell evaluates
from ``eval_seed``), and the human effort (demonstration and operator seconds, resets) with the
success per human-minute.
A grid with a ``train.seed`` axis gets a second table: each setting of the other axes with the
mean and standard deviation of its final success rate over the training seeds (and their n).
A grid with exactly two other axes gets the study's layout as well: rows = the first axis,
columns = the second. Each cell's own figures (initial states, end-effector paths, success and
data per round) are linked per cell.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

from autoil.results import stats
from autoil.results.report import outcomes
from autoil.results.stats import EQUIVALENCE_MARGIN, mean_t_interval, over_seeds_verdict, tost_p

SEED_AXIS = "train.seed"
FIGURES = ("initial_states.png", "trajectories.png", "success_per_round.png", "data_per_round.png")
"""A cell's own figures (its run's report and ``autoil plot``), linked from results.md."""


def _rate(ev: dict[str, Any] | None) -> dict[str, Any] | None:
    if not ev:
        return None
    return {k: ev[k] for k in ("successes", "trials", "success_rate", "ci95")}


def cell_dir(man: dict[str, Any], cell: dict[str, Any]) -> str:
    """A cell's run directory relative to the experiment's (by the manifest's layout)."""
    if man.get("layout") == "k8s":
        from autoil.experiment.k8s import run_dir

        return run_dir(cell["index"])
    return f"cells/{cell['id']}"


def cell_result(out: Path, cell: dict[str, Any], rel: str = "") -> dict[str, Any]:
    """One cell's row ({"id", "axes", "done": False} while it has no report); ``rel``: its run
    directory under ``out`` (default cells/<id>)."""
    rel = rel or f"cells/{cell['id']}"
    path = out / rel / "report.json"
    row: dict[str, Any] = {"id": cell["id"], "axes": cell["axes"], "done": path.exists()}
    if not row["done"]:
        return row
    rep = json.loads(path.read_text())
    pols = rep["policies"]
    final, first = pols[-1], pols[0]
    eff = rep.get("effort", {})
    human_s = sum(
        float(eff.get(k, 0.0)) for k in ("human_demo_s", "operator_s", "guided_human_demo_s")
    )
    row.update(
        final_round=final["round"],
        version=final["version"],
        algorithm=final.get("algorithm"),
        final=_rate(final["evaluation"]),
        round0=_rate(first["evaluation"]),
        data=final["data"] and {k: final["data"][k] for k in ("human", "autonomous")},
        human_s=round(human_s, 2),
        resets=eff.get("resets"),
        operator_s=eff.get("operator_s"),
        demo_s=eff.get("human_demo_s"),
        wall_s=eff.get("wall_s"),
        run_id=rep.get("run_id"),
    )
    fr = row["final"]
    row["success_per_human_minute"] = (
        round(fr["success_rate"] / (human_s / 60), 4) if fr and human_s > 0 else None
    )
    row["_outcomes"] = outcomes(final["evaluation"])
    o0 = outcomes(first["evaluation"])
    if final is not first and o0 and row["_outcomes"] and set(o0) & set(row["_outcomes"]):
        row["vs_round0"] = stats.compare(
            o0, row["_outcomes"], first_name="round 0", second_name=f"round {final['round']}"
        )
    row["figures"] = [f"{rel}/{f}" for f in FIGURES if (out / rel / f).exists()]
    variants = (final["evaluation"] or {}).get("variants") or {}
    row["variants"], row["_variant_outcomes"] = {}, {}
    for spec, v in variants.items():
        v0 = ((first["evaluation"] or {}).get("variants") or {}).get(spec)
        o, o0 = outcomes(v), outcomes(v0)
        row["variants"][spec] = {"final": _rate(v), "round0": _rate(v0)}
        row["_variant_outcomes"][spec] = o
        if final is not first and o and o0 and set(o) & set(o0):
            row["variants"][spec]["vs_round0"] = stats.compare(
                o0,
                o,
                first_name=f"round 0 on {spec}",
                second_name=f"round {final['round']} on {spec}",
            )
    return row


def seed_groups(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows grouped by every axis but ``train.seed``: n, mean (with its 95 % t-interval) and sd
    of the final rate; every group but the first also against the first, paired by seed: the
    mean difference with its t-interval, the TOST p at +-``EQUIVALENCE_MARGIN`` and the verdict
    (``differ`` / ``equivalent`` / ``not resolved``: autoil.results.stats.over_seeds_verdict)."""
    groups: dict[str, dict[str, Any]] = {}
    for r in rows:
        if not r["done"] or not r.get("final"):
            continue
        axes = {k: v for k, v in r["axes"].items() if k != SEED_AXIS}
        g = groups.setdefault(
            json.dumps(axes, sort_keys=True), {"axes": axes, "rates": [], "cells": []}
        )
        g["rates"].append(r["final"]["success_rate"])
        g["cells"].append(r["id"])
        g.setdefault("seeds", []).append(r["axes"].get(SEED_AXIS))
    out = []
    base: dict[Any, float] | None = None
    for g in groups.values():
        rates = g.pop("rates")
        by_seed = dict(zip(g.pop("seeds"), rates))
        ci = mean_t_interval(rates)
        row = {
            **g,
            "n_seeds": len(rates),
            "mean": round(statistics.fmean(rates), 4),
            "sd": round(statistics.stdev(rates), 4) if len(rates) > 1 else None,
            "mean_ci95": [round(ci[1], 4), round(ci[2], 4)] if ci else None,
        }
        if base is None:  # the grid's first setting: what the others are compared with
            base = by_seed
        else:
            diffs = [by_seed[k] - base[k] for k in sorted(by_seed, key=str) if k in base]
            dci, p = mean_t_interval(diffs), tost_p(diffs)
            row["vs_first"] = {
                "seeds": len(diffs),
                "mean_diff": round(statistics.fmean(diffs), 4) if diffs else None,
                "ci95": [round(dci[1], 4), round(dci[2], 4)] if dci else None,
                "tost_p": round(p, 4) if p is not None else None,
                "margin": EQUIVALENCE_MARGIN,
                "verdict": over_seeds_verdict(diffs),
            }
        out.append(row)
    return out


def axis_order(out: Path, man: dict[str, Any]) -> list[str]:
    """The axes in the grid file's order: the manifest's ``axis_order``, else (manifests written
    before it was recorded) the ``[axes]`` table of the ``grid.toml`` copied beside it. JSON with
    sorted keys cannot keep it in ``axes`` itself."""
    order = man.get("axis_order")
    if order is None and (out / "grid.toml").exists():
        from bus.config import read_toml

        order = list(read_toml(out / "grid.toml").get("axes", {}))
    if sorted(order or ()) != sorted(man["axes"]):
        order = sorted(man["axes"])
    return order


def build(out: Path) -> dict[str, Any]:
    out = Path(out)
    man = json.loads((out / "experiment.json").read_text())
    order = axis_order(out, man)
    man["axes"] = {k: man["axes"][k] for k in order}
    for c in man["cells"]:
        c["axes"] = {k: c["axes"][k] for k in order if k in c["axes"]}
    rows = [cell_result(out, c, cell_dir(man, c)) for c in man["cells"]]
    base = rows[man["baseline"]]
    for r in rows:
        if r is base or not r["done"] or not base["done"]:
            continue
        a, b = base.get("_outcomes"), r.get("_outcomes")
        if a is None or b is None:
            r["vs_baseline"] = {"error": "no per-trial outcomes recorded"}
            continue
        if not set(a) & set(b):
            r["vs_baseline"] = {"error": "no evaluation seeds in common with the baseline"}
            continue
        r["vs_baseline"] = stats.compare(a, b, first_name=base["id"], second_name=r["id"])
        for spec, v in r.get("variants", {}).items():  # the same comparison per variant
            a, b = base.get("_variant_outcomes", {}).get(spec), r["_variant_outcomes"].get(spec)
            if a and b and set(a) & set(b):
                v["vs_baseline"] = stats.compare(
                    a, b, first_name=f"{base['id']} on {spec}", second_name=f"{r['id']} on {spec}"
                )
    for r in rows:
        r.pop("_outcomes", None)
        r.pop("_variant_outcomes", None)
    res = {
        "schema": 1,
        "name": man["name"],
        "generated_unix": time.time(),
        "axes": man["axes"],
        "axis_order": order,
        "baseline": base["id"],
        "sharing": man["sharing"],
        "cells": rows,
        "done": sum(r["done"] for r in rows),
    }
    if SEED_AXIS in man["axes"]:
        res["seed_groups"] = seed_groups(rows)
    return res


def _ci(x: dict[str, Any] | None) -> str:
    if not x:
        return "-"
    return (
        f"{x['success_rate']:.2f} [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}] "
        f"({x['successes']}/{x['trials']})"
    )


def _diff(d: dict[str, Any] | None) -> str:
    if not d:
        return "-"
    if "error" in d:
        return d["error"]
    lo, hi = d["ci95"]
    return f"{d['difference']:+.2f} [{lo:+.2f}, {hi:+.2f}] (n {d['pairs']}, p {d['mcnemar_p']:.3g})"


def markdown(res: dict[str, Any]) -> str:
    axes = list(res["axes"])
    lines = [
        f"# Experiment {res['name']}",
        "",
        f"{res['done']}/{len(res['cells'])} cells done; baseline {res['baseline']}; shared "
        f"stages {'on' if res['sharing'] else 'off (--connect)'}. Success rates with their "
        "95 % Wilson interval and (successes/n); differences paired on the evaluation seeds "
        "both cells ran, with their 95 % interval, n and exact McNemar p.",
        "",
        "| cell | " + " | ".join(axes) + " | final round | success | round 0 | vs round 0 "
        "| vs baseline | human + auto episodes | human s | success / human-min |",
        "|" + "---|" * (len(axes) + 9),
    ]
    for r in res["cells"]:
        vals = " | ".join(str(r["axes"].get(a)) for a in axes)
        if not r["done"]:
            lines.append(f"| {r['id']} | {vals} | not finished |" + " |" * 7)
            continue
        d = r.get("data") or {}
        lines.append(
            f"| {r['id']} | {vals} | {r['final_round']} | {_ci(r['final'])} | "
            f"{_ci(r['round0'])} | {_diff(r.get('vs_round0'))} | "
            f"{_diff(r.get('vs_baseline')) if r['id'] != res['baseline'] else 'baseline'} | "
            f"{d.get('human', '-')} + {d.get('autonomous', '-')} | {r['human_s']} | "
            f"{r['success_per_human_minute'] if r['success_per_human_minute'] is not None else '-'}"
            " |"
        )
    if res.get("seed_groups"):
        others = [a for a in axes if a != SEED_AXIS]
        lines += [
            "",
            "## Over training seeds",
            "",
            "Means with their 95 % t-interval over training seeds; against the first setting, "
            "paired by seed: the mean difference [t 95 %], the equivalence test's p (TOST, "
            f"margin +-{EQUIVALENCE_MARGIN:g}) and what they support (`differ`: the interval "
            "excludes 0; `equivalent`: TOST p < 0.05; else `not resolved` — an interval that "
            'contains 0 is not "no effect").',
            "",
            "| " + " | ".join(others or ["setting"]) + " | seeds | mean success [t 95%] | sd | "
            "vs first [t 95%] | TOST p | verdict | cells |",
            "|" + "---|" * (max(1, len(others)) + 7),
        ]
        for g in res["seed_groups"]:
            vals = " | ".join(str(g["axes"].get(a)) for a in others) or "base"
            sd = "-" if g["sd"] is None else f"{g['sd']:.3f}"
            ci = g.get("mean_ci95")
            mean = f"{g['mean']:.3f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")
            v = g.get("vs_first")
            if v and v["ci95"]:
                vs = f"{v['mean_diff']:+.3f} [{v['ci95'][0]:+.2f}, {v['ci95'][1]:+.2f}]"
                tost, verdict = f"{v['tost_p']:.3f}", v["verdict"]
            elif v:
                vs, tost, verdict = (
                    f"{v['mean_diff']:+.3f}" if v["mean_diff"] is not None else "-",
                    "-",
                    v["verdict"],
                )
            else:
                vs, tost, verdict = "(first)", "-", "-"
            lines.append(
                f"| {vals} | {g['n_seeds']} | {mean} | {sd} | {vs} | {tost} | {verdict} | "
                f"{', '.join(g['cells'])} |"
            )
    others = [a for a in axes if a != SEED_AXIS]
    if len(others) == 2 and SEED_AXIS not in axes:
        rows_v, cols_v = res["axes"][others[0]], res["axes"][others[1]]
        by = {
            (json.dumps(r["axes"][others[0]]), json.dumps(r["axes"][others[1]])): r
            for r in res["cells"]
        }
        lines += [
            "",
            f"## {others[0]} (rows) by {others[1]} (columns)",
            "",
            f"| {others[0]} | " + " | ".join(str(c) for c in cols_v) + " |",
            "|" + "---|" * (len(cols_v) + 1),
        ]
        for rv in rows_v:
            cells = [by.get((json.dumps(rv), json.dumps(cv))) for cv in cols_v]
            lines.append(
                f"| {rv} | "
                + " | ".join(_ci(c.get("final")) if c and c["done"] else "-" for c in cells)
                + " |"
            )
    lines += variant_lines(res)
    figs = [(r["id"], f) for r in res["cells"] for f in r.get("figures", [])]
    if figs:
        lines += [
            "",
            "## Each cell's figures",
            "",
            "Initial states and end-effector paths of each cell's episodes, and its "
            "success and data per round (`autoil plot`, written by its run):",
            "",
        ]
        for cid in dict.fromkeys(c for c, _ in figs):
            lines.append(
                f"- {cid}: " + ", ".join(f"[{Path(f).stem}]({f})" for c, f in figs if c == cid)
            )
    return "\n".join(lines) + "\n"


def variant_lines(res: dict[str, Any]) -> list[str]:
    """The cells' final policies on each evaluation variant (``recipe.eval_variants``): rate,
    paired difference to the cell's round 0 and to the baseline cell on that variant."""
    specs = list(dict.fromkeys(s for r in res["cells"] for s in r.get("variants", {})))
    if not specs:
        return []
    axes = list(res["axes"])
    lines = [
        "",
        "## Out of distribution",
        "",
        "Each cell's final policy on the same seeded trials from each evaluation variant "
        "(actors.sim.variants), with the paired differences on that variant's trials.",
        "",
        "| cell | " + " | ".join(axes) + " | evaluated on | success | round 0 | vs round 0 | "
        "vs baseline |",
        "|" + "---|" * (len(axes) + 6),
    ]
    for r in res["cells"]:
        for spec in specs:
            v = r.get("variants", {}).get(spec)
            if not r["done"] or v is None:
                continue
            vals = " | ".join(str(r["axes"].get(a)) for a in axes)
            base = "baseline" if r["id"] == res["baseline"] else _diff(v.get("vs_baseline"))
            lines.append(
                f"| {r['id']} | {vals} | `{spec}` | {_ci(v['final'])} | "
                f"{_ci(v['round0'])} | {_diff(v.get('vs_round0'))} | {base} |"
            )
    return lines


def plot(res: dict[str, Any], path: Path) -> Path | None:
    """Bar chart of each finished cell's final success rate with its 95 % interval, beside its
    round 0 (pi_0, on the same trials) where the cell ran rounds after it."""
    done = [r for r in res["cells"] if r["done"] and r.get("final")]
    if not done:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [
        f"{r['id']}\n" + "\n".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in r["axes"].items())
        for r in done
    ]
    widest = max(len(line) for label in labels for line in label.split("\n"))
    per_bar = max(1.1, 0.055 * widest + 0.2)  # inches: a 7-pt label line of ``widest`` characters
    fig, ax = plt.subplots(figsize=(max(4.0, per_bar * len(done) + 1), 3.6))
    series = [("final", "final policy", "#4c72b0")]
    if any(r.get("final_round") and r.get("round0") for r in done):
        series.insert(0, ("round0", "round 0 (pi_0)", "#a6a6a6"))
    width = 0.8 / len(series)
    for j, (key, name, color) in enumerate(series):
        xs = [i + (j - (len(series) - 1) / 2) * width for i, r in enumerate(done) if r.get(key)]
        rs = [r[key] for r in done if r.get(key)]
        rates = [x["success_rate"] for x in rs]
        err = [
            [v - x["ci95"][0] for v, x in zip(rates, rs)],
            [x["ci95"][1] - v for v, x in zip(rates, rs)],
        ]
        ax.bar(xs, rates, width, yerr=err, capsize=3, color=color, label=name)
    ax.set_xticks(range(len(done)), labels, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"{res['name']}: success per cell")
    if len(series) > 1:
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(out: Path) -> dict[str, Any]:
    """Build and write results.json, results.md and success.png; returns the results."""
    out = Path(out)
    res = build(out)
    png = plot(res, out / "success.png")
    res["figures"] = [png.name] if png else []
    for name, text in (
        ("results.json", json.dumps(res, indent=1, sort_keys=True)),
        ("results.md", markdown(res) + (f"\n![success per cell]({png.name})\n" if png else "")),
    ):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out / name)
    return res
