"""``autoil train``: train a policy on a store's episodes and write checkpoints.

    autoil train --root STORE --config configs/lift_smoke.toml --out runs/lift [--steps N]

``--root`` is a store root (episodes under ``ROOT/episodes/<task>/<id>.mcap``) or any plain
directory of episode files (e.g. ``autoil demo --out DIR``); every ``*.mcap`` below it is read
and filtered by the ``[data]`` table. Checkpoints go to ``OUT/checkpoints/<version>.safetensors``
+ ``.json``, metrics (one JSON object per log interval) to ``OUT/metrics.jsonl``, the resolved
config to ``OUT/config.json``. Rerunning with the same OUT resumes. Data-parallel on W processes
(learner.distributed: gloo on CPU, NCCL on GPUs, one global batch)::

    torchrun --nproc-per-node W -m autoil.cli train --root STORE --config C.toml --out RUN
 Progress goes to stderr; the
last stdout line is a JSON summary.

``--novelty-ensemble CKPT ...`` (novelty reweighting, :mod:`learner.novelty`): the checkpoints
of an ensemble (``[novelty] members`` of them, trained on the same data with different seeds)
score every autonomous window by their disagreement (``[novelty] kind``), and training samples
those windows with weight ``exp(novelty / beta)``; the scores and weights go to
``OUT/novelty.npz`` and their summary (effective sample size ...) into the metrics.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from bus import config as cfglib
from bus.config import ConfigError, merge, read_toml, to_plain
from bus.errors import MessageError
from learner.dataset import WindowDataset, load_episodes
from learner.distributed import env_rank
from learner.novelty import NoveltyConfig, weight_by_ensemble
from learner.train import ExperimentConfig, load_experiment, train, with_steps
from policies.checkpoint import CheckpointError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil train", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root", type=Path, required=True, help="store root or directory of .mcap files"
    )
    p.add_argument(
        "--config", type=Path, required=True, help="experiment TOML ([policy] [train] [data])"
    )
    p.add_argument("--out", type=Path, required=True, help="output directory (resumed if present)")
    p.add_argument("--steps", type=int, help="override train.steps")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="override one config value (TOML syntax), e.g. --set train.batch_size=64",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--novelty-ensemble",
        nargs="+",
        type=Path,
        metavar="CKPT",
        help="reweight autonomous windows by this ensemble's disagreement "
        "(the [novelty] table: members, kind, beta, samples)",
    )
    return p


def run(
    cfg: ExperimentConfig,
    root: Path,
    out: Path,
    progress: bool = True,
    ensemble: list[Path] | None = None,
    ncfg: NoveltyConfig | None = None,
) -> dict:
    """Load the episodes, train, return the summary (also the CLI's last line)."""
    episodes = load_episodes(root, cfg.data)
    if not episodes:
        raise ValueError(f"no episodes under {root} pass the [data] selection")
    dataset = WindowDataset(
        episodes,
        cfg.policy.input_keys,
        cfg.policy.horizon,
        cfg.policy.n_obs_steps,
        cfg.policy.n_action_steps,
    )
    main = env_rank() == 0  # torchrun: only rank 0 writes (learner.distributed)
    out.mkdir(parents=True, exist_ok=True)
    if main:
        (out / "config.json").write_text(json.dumps(to_plain(cfg), indent=1))
    weight, extra = None, {}
    if ensemble:
        weight, extra = weight_by_ensemble(
            dataset,
            [e.meta.episode_id for e in episodes],
            ensemble,
            ncfg,
            out / "novelty.npz" if main else None,
        )
    with contextlib.ExitStack() as stack:
        mlog = stack.enter_context((out / "metrics.jsonl").open("a")) if main else None

        def log(m: dict) -> None:
            if mlog is not None:
                mlog.write(json.dumps(m) + "\n")
                mlog.flush()

        result = train(cfg, dataset, out, sample_weight=weight, progress=progress, log=log)
    ck = result.checkpoint
    if ck is None:  # a rank > 0 of a torchrun group: rank 0 wrote and reports
        return {}
    return {
        "version": ck.version,
        "checkpoint": str(out / "checkpoints" / f"{ck.version}.safetensors"),
        "sha256": ck.sha256,
        "step": ck.step,
        "n_parameters": ck.n_parameters,
        "episodes": len(episodes),
        "windows": len(dataset),
        "wall_s": round(result.wall_s, 2),
        "metrics": {**result.metrics, **extra},
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        data = merge(read_toml(args.config), args.set)
        cfg = with_steps(load_experiment(data), args.steps)
        ncfg = None
        if args.novelty_ensemble:
            ncfg = cfglib.load(NoveltyConfig, data, "novelty")
        summary = run(
            cfg,
            args.root,
            args.out,
            progress=not args.no_progress,
            ensemble=args.novelty_ensemble,
            ncfg=ncfg,
        )
    except (ConfigError, CheckpointError, MessageError, ValueError, KeyError, OSError) as exc:
        print(f"autoil train: {exc}", file=sys.stderr)
        return 2
    if summary:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
