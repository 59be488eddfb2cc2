"""``autoil success audit``: how wrong is a detector? Its confusion matrix against ground truth.

    autoil success audit --root STORE --detector pixel [--truth auto] [--json]

Predictions: the newest tags of ``--detector`` in the store's tag log; when the detector has no
tags at all (or with ``--offline``) it is run here on the store's episodes, configured from
``--config FILE.toml`` / ``--set`` (the ``[success]`` table, as the service reads it).
Truth: ``env`` (the simulator's ``env_success``), ``human`` (the newest ``human`` tags) or
``auto`` (human where a person labelled, else env; for ``--detector human`` always env).
Reported: TP/FP/TN/FN, false-positive rate FP/(FP+TN), false-negative rate FN/(FN+TP), and what
a successes-only filter F would do: ``let_in_wrongly`` = FP (failures kept as successes) and
``kept_out_wrongly`` = FN (successes thrown away). Episodes with an ``error`` verdict, no tag or no
truth are counted apart. Exit 0, or 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from bus import config as cfglib
from bus.errors import ConfigError
from episodes.format import EpisodeFileError
from success.config import SuccessConfig
from success.detectors import DetectorError, make_detector
from success.store_root import StoreRoot
from success.train import truth_of


def confusion(pairs: list[tuple[bool, bool]]) -> dict[str, Any]:
    """Counts and rates of (predicted, truth) pairs."""
    tp = sum(p and t for p, t in pairs)
    fp = sum(p and not t for p, t in pairs)
    fn = sum(t and not p for p, t in pairs)
    tn = len(pairs) - tp - fp - fn
    return {
        "n": len(pairs),
        "tp": tp,
        "fp": fp,
        "tn": tn,
        "fn": fn,
        "fp_rate": fp / (fp + tn) if fp + tn else None,
        "fn_rate": fn / (fn + tp) if fn + tp else None,
        "error": (fp + fn) / len(pairs) if pairs else None,
        "precision": tp / (tp + fp) if tp + fp else None,
        "let_in_wrongly": fp,
        "kept_out_wrongly": fn,
    }


def audit(
    root: StoreRoot,
    detector: str,
    cfg: SuccessConfig,
    *,
    truth: str = "auto",
    task: str | None = None,
    offline: bool = False,
) -> dict[str, Any]:
    """The audit report of ``detector`` over ``root``'s episodes (of ``task``, or all)."""
    human = root.latest_tags("human")
    tags = {} if offline else root.latest_tags(detector)
    source = "tags" if tags else "offline"
    if detector == "human":
        truth, source, tags = "env", "tags", human
    pairs: list[tuple[bool, bool]] = []
    counts = {"errors": 0, "untagged": 0, "no_truth": 0}
    reasons: dict[str, int] = {}
    built: dict[str, Any] = {}
    for ref in root.episodes(task):
        t = truth_of(ref, human, truth)
        if t is None:
            counts["no_truth"] += 1
            continue
        if source == "tags":
            tag = tags.get(ref.episode_id)
            if tag is None:
                counts["untagged"] += 1
                continue
            verdict, reason = tag.label, tag.reason
        else:
            verdict, reason = _run(root, ref, detector, cfg, built)
        if verdict == "error":
            counts["errors"] += 1
            reasons[reason[:80]] = reasons.get(reason[:80], 0) + 1
            continue
        pairs.append((verdict == "success", t))
    return {
        "detector": detector,
        "truth": truth,
        "source": source,
        "task": task,
        **confusion(pairs),
        **counts,
        "error_reasons": reasons,
    }


def _run(
    root: StoreRoot, ref: Any, name: str, cfg: SuccessConfig, built: dict[str, Any]
) -> tuple[str, str]:
    """('success'|'failure'|'error', reason) of running detector ``name`` on one episode."""
    try:
        if ref.task not in built:
            built[ref.task] = make_detector(name, ref.task, cfg)
        label, _ = built[ref.task].detect(root.read(ref))
    except (ValueError, DetectorError, EpisodeFileError) as exc:
        return "error", str(exc)
    return ("success" if label else "failure"), ""


def render(report: dict[str, Any]) -> str:
    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f}%"

    r = report
    return "\n".join(
        [
            f"detector {r['detector']} ({r['source']}) vs truth {r['truth']}: "
            f"{r['n']} episodes judged",
            "                 truth success  truth failure",
            f"  said success   {r['tp']:>13}  {r['fp']:>13}",
            f"  said failure   {r['fn']:>13}  {r['tn']:>13}",
            f"false-positive rate {pct(r['fp_rate'])}, false-negative rate {pct(r['fn_rate'])}, "
            f"error {pct(r['error'])}",
            f"successes-only filter: {r['let_in_wrongly']} failure(s) let in wrongly, "
            f"{r['kept_out_wrongly']} success(es) kept out wrongly",
            f"not judged: {r['errors']} error verdict(s), {r['untagged']} untagged, "
            f"{r['no_truth']} without truth",
        ]
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil success audit", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root",
        required=True,
        type=Path,
        help="store root or any folder of episode files (read offline)",
    )
    p.add_argument("--detector", required=True, choices=("env", "pixel", "classifier", "human"))
    p.add_argument("--truth", choices=("env", "human", "auto"), default="auto")
    p.add_argument("--task", help="only this task's episodes")
    p.add_argument("--offline", action="store_true", help="run the detector even if tags exist")
    p.add_argument("--checkpoint", help="classifier checkpoint for --task (offline runs)")
    p.add_argument("--config", "-c", action="append", default=[], metavar="FILE.toml")
    p.add_argument("--set", action="append", default=[], metavar="success.KEY=VALUE")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def load_config(args: argparse.Namespace) -> SuccessConfig:
    data: dict[str, Any] = {}
    for path in args.config:
        data.update(cfglib.read_toml(path))
    data = cfglib.merge(data, args.set)
    cfg = cfglib.load(SuccessConfig, data, "success")
    if args.checkpoint:
        if not args.task:
            raise ConfigError("--checkpoint needs --task")
        cfg = cfglib.build(
            SuccessConfig, {**data.get("success", {}), "classifiers": {args.task: args.checkpoint}}
        )
    return cfg


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = audit(
            StoreRoot(args.root),
            args.detector,
            load_config(args),
            truth=args.truth,
            task=args.task,
            offline=args.offline,
        )
    except (ConfigError, FileNotFoundError) as exc:
        print(f"autoil success audit: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, sort_keys=True) if args.json else render(report))
    return 0
