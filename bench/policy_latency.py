"""Inference latency per action chunk of policy checkpoints, on CPU, batch 1.

    .venv/bin/python bench/policy_latency.py CKPT.safetensors [CKPT ...] --episode EP.mcap \\
        [--calls 50] [--threads 1]

Loads each checkpoint as an actor does (policies.runtime), feeds it the first observations of a
recorded episode, and times ``predict_action`` (one decision: a chunk of Ta actions); prints
the median and the 90th percentile in milliseconds, with the algorithm and the sampler settings.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from episodes.format import read_episode
from policies.runtime import DiffusionRuntime


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--episode", required=True, type=Path, help="observations to feed")
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ep = read_episode(args.episode)
    obs = [{k: v[i] for k, v in ep.steps.obs.items()} for i in range(2)]
    for path in args.checkpoints:
        rt = DiffusionRuntime.from_path(path)
        cfg = rt.meta.config["policy"]
        for _ in range(3):  # warm-up
            rt.predict_action(obs)
        times = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            chunk = rt.predict_action(obs)
            times.append((time.perf_counter() - t0) * 1000)
        times.sort()
        print(json.dumps({
            "checkpoint": path.name, "algorithm": rt.meta.algorithm,
            "sampler": cfg.get("sampler"), "inference_steps": cfg.get("num_inference_steps"),
            "n_parameters": rt.meta.n_parameters, "chunk": list(chunk.shape),
            "median_ms": round(statistics.median(times), 2),
            "p90_ms": round(times[int(0.9 * (len(times) - 1))], 2), "threads": args.threads,
        }))


if __name__ == "__main__":
    main()
