"""Inference latency per action chunk of policy checkpoints, on CPU, batch 1.

    .venv/bin/python bench/policy_latency.py [CKPT.safetensors ...] [--config TOML ...] \\
        [--baseline] --episode EP.mcap [--calls 50] [--threads 1]

Loads each checkpoint as an actor does (policies.runtime), feeds it the first observations of a
recorded episode, and times ``predict_action`` (one decision: a chunk of Ta actions); prints
the median and the 90th percentile in milliseconds, with the algorithm and the sampler settings.
``--config`` times the ``[policy]`` of a TOML file untrained (weights at their seeded init,
normaliser fitted on the episode: latency depends on the sizes, not the weights), checkpointed
and loaded in memory the same way; ``--baseline`` adds, for each such config that is not
Diffusion Policy's, the Diffusion Policy of the same table without its own keys (for IDQL: its
actor alone, one proposal instead of ``num_samples``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch

from bus.config import read_toml
from episodes.format import Episode, read_episode
from learner.dataset import WindowDataset
from learner.train import load_policy_config
from policies.algorithms import algorithm_of, classes
from policies.checkpoint import checkpoint_bytes
from policies.diffusion import DiffusionConfig
from policies.runtime import DiffusionRuntime


def untrained(table: dict, ep: Episode) -> DiffusionRuntime:
    """The runtime of an untrained policy of ``[policy]`` ``table``, fitted on ``ep``."""
    config = load_policy_config(table)
    algorithm = algorithm_of(config)
    ds = WindowDataset(
        [ep], config.input_keys, config.horizon, config.n_obs_steps, config.n_action_steps
    )
    torch.manual_seed(0)
    policy = classes(algorithm)[1](config, ds.spec(config.image_keys, algorithm))
    stats = ds.stats_data()
    policy.normalizer.fit({k: stats[k] for k in policy.normalized_keys}, config.normalization)
    return DiffusionRuntime.from_bytes(checkpoint_bytes(policy.eval(), step=0, config={}))


def from_configs(
    paths: list[Path], ep: Episode, baseline: bool
) -> list[tuple[str, DiffusionRuntime]]:
    """(label, runtime) of every ``--config`` (and its Diffusion Policy baseline)."""
    out = []
    dp_keys = {f.name for f in dataclasses.fields(DiffusionConfig)}
    for path in paths:
        table = dict(read_toml(path)["policy"])
        out.append((f"{path.name} (untrained)", untrained(table, ep)))
        if baseline and table.get("algorithm", "diffusion") != "diffusion":
            dp = {k: v for k, v in table.items() if k in dp_keys}
            out.append((f"{path.name} as diffusion (untrained)", untrained(dp, ep)))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="*", type=Path)
    p.add_argument(
        "--config",
        action="append",
        default=[],
        type=Path,
        help="time this TOML's [policy], untrained (repeatable)",
    )
    p.add_argument(
        "--baseline",
        action="store_true",
        help="with --config: also its Diffusion Policy of the same sizes",
    )
    p.add_argument("--episode", required=True, type=Path, help="observations to feed")
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    if not args.checkpoints and not args.config:
        p.error("give checkpoints or --config")
    torch.set_num_threads(args.threads)
    ep = read_episode(args.episode)
    obs = [{k: v[i] for k, v in ep.steps.obs.items()} for i in range(2)]
    runtimes = [(path.name, DiffusionRuntime.from_path(path)) for path in args.checkpoints]
    for name, rt in runtimes + from_configs(args.config, ep, args.baseline):
        cfg = rt.meta.config["policy"]
        for _ in range(3):  # warm-up
            rt.predict_action(obs)
        times = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            chunk = rt.predict_action(obs)
            times.append((time.perf_counter() - t0) * 1000)
        times.sort()
        print(
            json.dumps(
                {
                    "checkpoint": name,
                    "algorithm": rt.meta.algorithm,
                    "sampler": cfg.get("sampler"),
                    "inference_steps": cfg.get("num_inference_steps"),
                    "proposals": cfg.get("num_samples", 1),
                    "n_parameters": rt.meta.n_parameters,
                    "chunk": list(chunk.shape),
                    "median_ms": round(statistics.median(times), 2),
                    "p90_ms": round(times[int(0.9 * (len(times) - 1))], 2),
                    "threads": args.threads,
                }
            )
        )


if __name__ == "__main__":
    main()
