"""Success rate, steps and operator time of the scripted demonstrators over seeded episodes.

    PYTHONPATH=. python bench/demonstrator_success.py --task Lift --episodes 50 [--quality 0.9]

Episode i uses reset seed ``seed + i`` and demonstrator rng ``default_rng(seed + i)``. Low-dim only.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from actors.demonstrators import DemoConfig, make_demonstrator, run_demo_episode
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--quality", type=float, default=DemoConfig.quality)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true", help="print one line per episode")
    args = parser.parse_args(argv)

    config = DemoConfig(quality=args.quality, seed=args.seed)
    cell = RobosuiteCell(SimCellConfig(task=args.task, seed=args.seed))
    demo = make_demonstrator(args.task, config)
    successes, steps, op_s, wall = [], [], [], []
    try:
        for i in range(args.episodes):
            t0 = time.perf_counter()
            seed = args.seed + i
            r = run_demo_episode(cell, demo, np.random.default_rng(seed), seed=seed)
            wall.append(time.perf_counter() - t0)
            successes.append(r.success)
            steps.append(r.n_steps)
            op_s.append(r.operator_seconds)
            if args.verbose:
                print(
                    f"episode {i:3d} seed {seed}: success={r.success} steps={r.n_steps} "
                    f"operator_s={r.operator_seconds:.1f} phase={getattr(demo, 'phase', '?')}"
                )
    finally:
        cell.close()
    n = len(successes)
    print(f"task={args.task} quality={args.quality} episodes={n} seed={args.seed}")
    print(f"success_rate={np.mean(successes):.3f} ({sum(successes)}/{n})")
    print(
        f"mean_steps={np.mean(steps):.1f} (successes only: "
        f"{np.mean([s for s, ok in zip(steps, successes, strict=True) if ok] or [np.nan]):.1f})"
    )
    print(f"mean_operator_s={np.mean(op_s):.2f}")
    print(f"mean_wall_s_per_episode={np.mean(wall):.2f} (includes reset)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
