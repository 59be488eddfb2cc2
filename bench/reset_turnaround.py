"""Reset turnaround (tag -> verified ready) of a 2-cell fleet following resets.

Real processes on loopback: ``autoil store``, ``autoil reset``, two Lift sim actors (low-dim,
scripted quality 0.0 so that failed episodes feed the explicit-state list) with 5% injected reset
failures, tags published from the commit events, an operator who answers every request after
0.2 s. Measured two ways: by the service (tag received -> verified result, its accounting) and by
the observer (tag published -> the verified ``ResetResult``'s timestamp), p50/p99 over all resets
that followed a tag. The turnaround includes the pick-and-place or retract motion, the planner and
cell model rebuilds of a seeded Lift draw (hard reset) and the bus round trips; retries and operator
waits are in the tail.

Run: ``.venv/bin/python bench/reset_turnaround.py [--episodes 100]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.conftest import Procs
from tests.reset_service.fleet import run_fleet


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="episodes in total (2 cells)")
    p.add_argument("--fail-prob", type=float, default=0.05)
    args = p.parse_args(argv)
    procs = Procs()
    t0 = time.monotonic()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            seen, acct, _ = run_fleet(
                procs,
                Path(tmp),
                episodes_per_cell=args.episodes // 2,
                fail_prob=args.fail_prob,
                timeout_s=1800,
            )
    finally:
        procs.stop_all()
    wall = time.monotonic() - t0
    tag_t = {eid: tag.t_unix_ns for eid, tag in seen.tags.items()}
    plans = {pl.plan_id: pl for _, pl in seen.plans}
    obs = [
        (r.t_unix_ns - tag_t[plans[r.plan_id].after_episode_id]) / 1e9
        for _, r in seen.results
        if r.ok and r.verified and r.plan_id in plans and plans[r.plan_id].after_episode_id in tag_t
    ]
    total = acct["total"]
    picks = [
        float(r.details["place_error_m"])
        for _, r in seen.results
        if r.details.get("skill") == "pick_and_place" and "place_error_m" in r.details
    ]
    natural = [
        r.reason
        for _, r in seen.results
        if not (r.ok and r.verified) and "injected" not in r.reason
    ]
    skills = sorted({r.details.get("skill", "?") for _, r in seen.results})
    out = {
        "host": f"{platform.node()} {os.cpu_count()} cpus",
        "episodes": total["episodes"],
        "resets": total["resets"],
        "plans": total["plans"],
        "failures": total["failures"],
        "failure_rate": round(total["failure_rate"], 4),
        "operator_requests": total["operator_requests"],
        "operator_s": total["operator_s"],
        "violations": total["violations"],
        "service_turnaround_p50_s": round(total["turnaround_p50_s"], 3),
        "service_turnaround_p99_s": round(total["turnaround_p99_s"], 3),
        "observer_turnaround_p50_s": round(float(np.percentile(obs, 50)), 3) if obs else None,
        "observer_turnaround_p99_s": round(float(np.percentile(obs, 99)), 3) if obs else None,
        "observer_n": len(obs),
        "wall_s": round(wall, 1),
        "skills": skills,
        "pick_and_place_n": len(picks),
        "place_error_p50_m": round(float(np.median(picks)), 4) if picks else None,
        "place_error_max_m": round(max(picks), 4) if picks else None,
        "failures_not_injected": natural,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
