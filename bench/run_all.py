"""``make bench``: run every benchmark in bench/ in turn and print what each measured.

Benchmarks are not tests: they print figures (and what they were compared against); the figures
that were recorded, with the machine, are in bench/RESULTS.md. Scripts that need a GPU skip the
GPU part when none is present. ``--quick`` uses smaller sizes (for a smoke check).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent

# (script, full args, quick args)
SUITE: tuple[tuple[str, list[str], list[str]], ...] = (
    ("codec.py", [], ["--repeat", "3"]),
    (
        "demonstrator_success.py",
        ["--task", "Lift", "--episodes", "50"],
        ["--task", "Lift", "--episodes", "5"],
    ),
    (
        "demonstrator_success.py",
        ["--task", "NutAssemblySquare", "--episodes", "50"],
        ["--task", "NutAssemblySquare", "--episodes", "3"],
    ),
    (
        "actor_overhead.py",
        ["--episodes", "3", "--repeats", "3"],
        ["--episodes", "1", "--repeats", "1"],
    ),
    ("store_ingest.py", [], ["--episodes", "4"]),
    (
        "train_step.py",
        ["--config", "configs/lift_smoke.toml", "--threads", "1"],
        ["--config", "configs/lift_smoke.toml", "--iters", "2"],
    ),
    ("train_step.py", ["--threads", "1"], ["--iters", "2"]),
    (
        "inference.py",
        ["--config", "configs/lift_smoke.toml", "--threads", "1"],
        ["--config", "configs/lift_smoke.toml", "--repeat", "3"],
    ),
    ("inference.py", ["--threads", "1"], ["--repeat", "3"]),
    ("data_loading.py", [], ["--batches", "20", "--steps", "2"]),
    ("checkpoint_propagation.py", [], ["--actors", "1"]),
    ("success_detectors.py", [], []),
    ("reset_turnaround.py", [], ["--episodes", "10"]),
    (
        "telemetry_overhead.py",
        ["--episodes", "3", "--repeats", "4"],
        ["--episodes", "1", "--repeats", "1"],
    ),
    ("scaling.py", [], ["--actors", "1", "--followers", "1", "--clients", "1", "--episodes", "2"]),
    ("gpu_estimate.py", [], ["--sim-steps", "16"]),
    (
        "dispatch_bench.py",
        ["--trials", "10000", "--cells", "64", "128", "256", "--churn-s", "1"],
        ["--trials", "200", "--cells", "8", "--churn-s", "1"],
    ),
)


REFERENCE = REPO / "runs" / "reference"
"""bench/reference.sh puts the reference Diffusion Policy here (diffusion_policy/, deps/)."""
SIDE_BY_SIDE = ("train_step.py", "inference.py")
"""Timed against the reference in the same process when it is present."""


def reference_args() -> list[str]:
    """``--reference ...`` for the side-by-side scripts, or [] (said loudly) without it."""
    ref, deps = REFERENCE / "diffusion_policy", REFERENCE / "deps"
    if (ref / "diffusion_policy").is_dir() and (deps / "diffusers").is_dir():
        return ["--reference", str(ref), "--reference-path", str(deps)]
    print(
        f"== NOTE: no reference Diffusion Policy under {REFERENCE}: train_step.py and "
        "inference.py time autoil alone; `bash bench/reference.sh` fetches it for the "
        "side-by-side ratios",
        flush=True,
    )
    return []


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only", help="run only scripts whose name contains this")
    args = p.parse_args()
    env = dict(os.environ, PYTHONPATH=str(REPO), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    failed = 0
    ref = reference_args()
    for script, full, quick in SUITE:
        if args.only and args.only not in script:
            continue
        path = BENCH / script
        if not path.exists():
            print(f"== {script}: not present yet, skipped", flush=True)
            continue
        argv = (quick if args.quick else full) + (ref if script in SIDE_BY_SIDE else [])
        print(f"== {script} {' '.join(argv)}", flush=True)
        t0 = time.monotonic()
        rc = subprocess.call([sys.executable, str(path), *argv], cwd=REPO, env=env)
        print(f"== {script}: exit {rc} in {time.monotonic() - t0:.0f} s", flush=True)
        failed += rc != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
