"""``autoil episodes replay FILE [--check]``: replay an episode's actions from its initial state.

Rebuilds the cell from the episode's recorded cell config, restores the recorded initial state
exactly, steps the recorded actions and compares the simulator states with the recorded ones.
Prints the max absolute deviation; with ``--check`` exits 0 only when it is under ``--tol``
(1e-6 by default), 1 otherwise (2 when the file cannot be replayed at all).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from actors.collect import cell_config_from_json
from actors.sim.replay import max_deviation, replay
from actors.sim.wire import from_wire
from episodes.format import EpisodeFileError, read_episode


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil episodes replay", description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="episode .mcap file(s)")
    p.add_argument("--check", action="store_true", help="exit 1 unless every deviation < --tol")
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--json", action="store_true", help="one JSON object per file")
    return p


def replay_file(path: Path) -> dict:
    """Replay one file; returns its report (raises ValueError when it cannot be replayed)."""
    ep = read_episode(path)
    if ep.initial_state is None or ep.steps.states is None:
        raise ValueError(f"{path}: no initial state or no recorded simulator states to compare")
    if "cell_config" not in ep.meta.extra:
        raise ValueError(f"{path}: no cell_config in the metadata (not a simulated episode)")
    cell_cfg = cell_config_from_json(ep.meta.extra["cell_config"])
    states = replay(cell_cfg, from_wire(ep.initial_state), np.asarray(ep.steps.actions))
    dev = max_deviation(np.asarray(ep.steps.states), states[: ep.meta.n_steps])
    return {
        "file": str(path),
        "episode_id": ep.meta.episode_id,
        "task": ep.meta.task,
        "n_steps": ep.meta.n_steps,
        "max_deviation": dev,
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    worst, failed = 0.0, False
    for path in args.files:
        try:
            report = replay_file(path)
        except (EpisodeFileError, ValueError, OSError) as exc:
            print(f"autoil episodes replay: {exc}", file=sys.stderr)
            failed = True
            continue
        worst = max(worst, report["max_deviation"])
        report["ok"] = report["max_deviation"] < args.tol
        if args.json:
            print(json.dumps(report))
        else:
            verdict = "ok" if report["ok"] else "DEVIATES"
            print(
                f"{path}: {report['n_steps']} steps, max deviation {report['max_deviation']:.3g} "
                f"({verdict}, tol {args.tol:g})"
            )
    if failed:
        return 2
    return 1 if args.check and worst >= args.tol else 0
