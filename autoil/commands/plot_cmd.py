"""``autoil plot``: the study's qualitative figures from a store, as PNG files.

    autoil plot initial-states --root STORE [--out initial_states.png] [--task Lift] [--failures]
    autoil plot trajectories   --root STORE [--out trajectories.png] [--max-episodes 40]

``initial-states``: a top view (x, y in metres, robosuite's world frame) of every
episode's initial object position, human demonstrations and successful autonomous rollouts
superimposed (``--failures`` adds the failed ones). The position is the first two entries of
the ``object`` observation at step 0 (robosuite's object-state: the first object's position,
e.g. Lift's cube, Square's nut). ``trajectories``: the 3D end-effector paths
(``robot0_eef_pos``) of each data source side by side. One row of panels per task.

An episode is a success by its newest tag (any detector), else by the simulator's ground truth.
``--root`` is a store root (index, tags) or any folder of episode files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from autoil.results.figures import GROUPS, load_samples, plot_initial_states, plot_trajectories


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil plot", description=__doc__.split("\n\n")[0])
    p.add_argument("figure", choices=("initial-states", "trajectories"))
    p.add_argument("--root", required=True, type=Path, help="store root or folder of episodes")
    p.add_argument(
        "--out",
        type=Path,
        help="PNG file (default: initial_states.png / trajectories.png in the current directory)",
    )
    p.add_argument("--task", help="only this task")
    p.add_argument(
        "--failures",
        action="store_true",
        help="initial-states: also show failed autonomous rollouts",
    )
    p.add_argument(
        "--max-episodes",
        type=int,
        default=40,
        help="trajectories: at most this many paths per panel",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    samples = load_samples(args.root, args.task)
    if not samples:
        print(f"autoil plot: no human or autonomous episodes in {args.root}", file=sys.stderr)
        return 1
    out = args.out or Path(args.figure.replace("-", "_") + ".png")
    if args.figure == "initial-states":
        plot_initial_states(samples, out, args.failures)
    else:
        plot_trajectories(samples, out, args.max_episodes)
    counts = {g: sum(s.group == g for s in samples) for g in GROUPS}
    print(f"autoil plot: wrote {out} ({', '.join(f'{g}: {n}' for g, n in counts.items())})")
    return 0
