"""``autoil experiment``: a grid of recipe runs from one file, shared stages run once, the tables.

    autoil experiment configs/study/lift_scales.toml --out runs/scales [--jobs 2]
    autoil experiment configs/study/lift_scales.toml --out runs/scales --resume   # after a crash
    autoil experiment report runs/scales                  # rebuild results.md/json/png

The grid file (:mod:`autoil.experiment.grid`) names a base recipe config and the axes to vary;
each cell is one ``autoil run`` (:mod:`autoil.experiment.runner`); cells whose first stages
have the same inputs share them (:mod:`autoil.recipe.keys`); the tables and figures
(:mod:`autoil.experiment.results`) come from the cells' reports alone. Exit status: 0 every
cell done, 2 a bad grid or arguments, 3 a cell failed (its log is named; ``--resume`` retries
it), 130 interrupted (``--resume`` continues).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bus.errors import ConfigError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil experiment", description=__doc__.split("\n\n")[0])
    p.add_argument("grid", type=Path, help="grid TOML ([experiment] base = ..., [axes], [set])")
    p.add_argument("--out", type=Path, help="experiment directory (default runs/<name>)")
    p.add_argument("--resume", action="store_true", help="continue the experiment in --out")
    p.add_argument(
        "--jobs",
        "-j",
        type=int,
        default=1,
        help="cells run at once (each is a whole recipe: store, learner, cells; on 2 cores, 1)",
    )
    p.add_argument(
        "--connect",
        "-e",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="every cell uses the services of a running fleet (stages are then not "
        "shared: the fleet's store is not the cells' own)",
    )
    p.add_argument(
        "--k8s",
        action="store_true",
        help="write DIR/k8s/{configmap,job}.json: the cells as a Kubernetes Indexed "
        "Job against the fleet at --connect (runs nothing here; "
        "autoil/experiment/k8s.py)",
    )
    p.add_argument(
        "--image",
        help="with --k8s: the container image the Job runs (default: autoil:VERSION, the "
        "image deploy/README.md builds; a registry's name, e.g. registry.example/autoil:0.1.0)",
    )
    p.add_argument(
        "--plan", action="store_true", help="print the cells and what they share, run nothing"
    )
    return p


def report_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="autoil experiment report",
        description="rebuild DIR/results.md, results.json and success.png from the cells' reports",
    )
    p.add_argument("dir", type=Path)
    args = p.parse_args(argv)
    from autoil.experiment import results

    if not (args.dir / "experiment.json").is_file():
        print(
            f"autoil experiment report: {args.dir} holds no experiment (experiment.json)",
            file=sys.stderr,
        )
        return 2
    res = results.write(args.dir)
    print(f"{res['done']}/{len(res['cells'])} cells done: {args.dir / 'results.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["report"]:
        return report_main(argv[1:])
    args = build_parser().parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from autoil.experiment import results
    from autoil.experiment.grid import load_grid, plan
    from autoil.experiment.runner import GridRunner, say

    try:
        grid = load_grid(args.grid)
        if args.plan:
            forks, snaps = plan(grid.cells)
            for c in grid.cells:
                f = forks.get(c.index)
                share = f"forks after {f.stage} of c{f.source:03d}" if f else "runs every stage"
                leave = ", ".join(snaps.get(c.index, {})) or "-"
                print(f"{c.id} {c.label()}: {share}; snapshots after: {leave}")
            return 0
        out = args.out or Path("runs") / grid.name
        if args.image and not args.k8s:
            raise ConfigError("--image sets the Kubernetes Job's image: give it with --k8s")
        if args.k8s and len(args.connect) != 1:
            raise ConfigError(
                "--k8s needs the fleet's router as one --connect ENDPOINT (e.g. "
                "tls/router:7447 inside the cluster)"
            )
        runner = GridRunner(
            grid,
            out,
            resume=args.resume,
            jobs=args.jobs,
            connect=tuple(args.connect),
            layout="k8s" if args.k8s else "local",
        )
        if args.k8s:
            from autoil.experiment import k8s

            paths = k8s.write(grid, runner.out, args.connect[0], args.jobs, args.image or k8s.IMAGE)
            print(
                f"wrote {', '.join(map(str, paths))}: {len(grid.cells)} cells, {args.jobs} at "
                f"a time. Run: kubectl -n autoil apply -f {paths[0].parent}/ ; then copy the "
                f"claim {k8s.CLAIM}'s cells/ into {runner.out / 'cells'}/ and run: autoil "
                f"experiment report {runner.out}"
            )
            return 0
    except (ConfigError, ValueError, OSError) as exc:
        print(f"autoil experiment: {exc}", file=sys.stderr)
        return 2
    try:
        failed = runner.run()
    except KeyboardInterrupt:
        print(
            f"\nautoil experiment: interrupted; continue with: autoil experiment {args.grid} "
            f"--out {out} --resume",
            file=sys.stderr,
        )
        return 130
    except RuntimeError as exc:  # no cell can start
        print(f"autoil experiment: {exc}", file=sys.stderr)
        return 3
    res = results.write(runner.out)
    say(f"results: {runner.out / 'results.md'} ({res['done']}/{len(res['cells'])} cells done)")
    if failed:
        print(
            f"autoil experiment: {len(failed)} cell(s) failed: "
            f"{', '.join(grid.cells[i].id for i in failed)}; read their logs in "
            f"{runner.out / 'cells'}, then run again with --resume",
            file=sys.stderr,
        )
        return 3
    return 0
