"""``autoil success train``: fit the success classifier on a store root's labelled episodes.

    autoil success train --root STORE [--out FILE] [--camera agentview] [--labels auto]

Labels: ``env`` (the simulator's ground truth), ``human`` (the newest ``human`` tag) or ``auto``
(human where a person labelled, else env). A stratified ``--val-fraction`` of episodes is held
out; the decision threshold is calibrated on it (the threshold with the fewest validation
errors; ties -> nearest 0.5). Both the uncalibrated (0.5) validation error, which is an unbiased
estimate, and the calibrated one (optimistic: chosen on the same data) are reported. Writes
``FILE.safetensors`` + ``FILE.json`` and prints a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from episodes.format import EpisodeFileError
from success.classifier_model import ClassifierSpec, SuccessNet, frames_to_input, save_classifier
from success.detectors.base import DetectorError, final_frames
from success.store_root import StoreRoot


@dataclass(frozen=True)
class Samples:
    """N labelled examples: ``x`` (N, To*3, h, w) float32, ``y`` (N,) float32 in {0, 1}."""

    ids: tuple[str, ...]
    x: torch.Tensor
    y: torch.Tensor


def truth_of(ref, human: dict, labels: str) -> bool | None:
    """The label of one episode under ``labels`` (env|human|auto); None when it has none."""
    tag = human.get(ref.episode_id)
    h = None if tag is None or tag.label == "error" else tag.label == "success"
    if labels == "human":
        return h
    if labels == "env":
        return ref.env_success
    return h if h is not None else ref.env_success


def load_samples(root: StoreRoot, spec: ClassifierSpec, *, task: str, labels: str) -> Samples:
    """Every readable episode of ``task`` with a label and enough frames (others skipped)."""
    human = root.latest_tags("human")
    ids, xs, ys = [], [], []
    for ref in root.episodes(task):
        truth = truth_of(ref, human, labels)
        if truth is None:
            continue
        try:
            frames = final_frames(root.read(ref), spec.camera, spec.n_frames)
        except (EpisodeFileError, DetectorError):
            continue
        ids.append(ref.episode_id)
        xs.append(frames_to_input(frames, spec.image_hw))
        ys.append(float(truth))
    if not ids:
        raise ValueError(f"no labelled {task} episodes with camera {spec.camera} in {root.root}")
    return Samples(tuple(ids), torch.stack(xs), torch.tensor(ys))


def split(samples: Samples, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Stratified (train_idx, val_idx); each class keeps >= 1 validation example if it can."""
    rng = np.random.default_rng(seed)
    train, val = [], []
    y = samples.y.numpy()
    for cls in (0.0, 1.0):
        idx = rng.permutation(np.flatnonzero(y == cls))
        k = int(round(len(idx) * val_fraction)) if len(idx) > 1 else 0
        k = max(k, 1) if len(idx) > 1 and val_fraction > 0 else k
        val.extend(idx[:k])
        train.extend(idx[k:])
    return np.array(sorted(train), int), np.array(sorted(val), int)


def augment(x: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """Random shifts by up to ``pad`` pixels (replicate padding), one per example."""
    if pad == 0:
        return x
    n, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(n)])


def fit(
    net: SuccessNet,
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    epochs: int,
    batch: int,
    lr: float,
    seed: int,
    pad: int = 3,
) -> list[float]:
    """Train with AdamW and class-balanced BCE; the mean loss per epoch."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    pos = float(y.sum())
    pos_weight = torch.tensor((len(y) - pos) / pos if pos else 1.0)
    losses = []
    net.train()
    for _ in range(epochs):
        order, total = torch.randperm(len(y), generator=gen), 0.0
        for i in range(0, len(y), batch):
            idx = order[i : i + batch]
            logits = net(augment(x[idx], pad, gen))
            loss = F.binary_cross_entropy_with_logits(logits, y[idx], pos_weight=pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(y))
    return losses


@torch.no_grad()
def probabilities(net: SuccessNet, x: torch.Tensor) -> np.ndarray:
    net.eval()
    return torch.sigmoid(torch.cat([net(x[i : i + 256]) for i in range(0, len(x), 256)])).numpy()


def calibrate(p: np.ndarray, y: np.ndarray) -> float:
    """The threshold with the fewest errors on (p, y); ties -> the one nearest 0.5."""
    candidates = np.unique(np.concatenate([[0.5], p, np.nextafter(p, 2.0)]))
    errors = np.array([np.sum((p >= t) != (y > 0.5)) for t in candidates])
    best = np.flatnonzero(errors == errors.min())
    return float(candidates[best[np.argmin(np.abs(candidates[best] - 0.5))]])


def error_rates(p: np.ndarray, y: np.ndarray, threshold: float) -> dict[str, float]:
    pred, truth = p >= threshold, y > 0.5
    fp, fn = int(np.sum(pred & ~truth)), int(np.sum(~pred & truth))
    neg, pos = int(np.sum(~truth)), int(np.sum(truth))
    return {
        "error": (fp + fn) / max(len(y), 1),
        "fp_rate": fp / max(neg, 1),
        "fn_rate": fn / max(pos, 1),
        "fp": fp,
        "fn": fn,
        "n": len(y),
    }


def train_classifier(
    samples: Samples,
    spec: ClassifierSpec,
    *,
    val_fraction: float = 0.2,
    epochs: int = 30,
    batch: int = 32,
    lr: float = 2e-3,
    seed: int = 0,
) -> tuple[SuccessNet, ClassifierSpec]:
    """Fit on the training split, calibrate on the validation split; the spec gains
    ``threshold``, ``metrics`` (validation errors at 0.5 and calibrated) and ``train``."""
    torch.manual_seed(seed)
    train_idx, val_idx = split(samples, val_fraction, seed)
    if len(train_idx) == 0 or len(np.unique(samples.y[train_idx].numpy())) < 2:
        raise ValueError("the training split needs both successes and failures")
    net = SuccessNet(spec)
    t0 = time.monotonic()
    losses = fit(
        net,
        samples.x[train_idx],
        samples.y[train_idx],
        epochs=epochs,
        batch=batch,
        lr=lr,
        seed=seed,
    )
    metrics: dict[str, float] = {
        "train_loss": losses[-1],
        "train_s": time.monotonic() - t0,
        "n_train": len(train_idx),
        "n_val": len(val_idx),
    }
    threshold = 0.5
    if len(val_idx):
        p, y = probabilities(net, samples.x[val_idx]), samples.y[val_idx].numpy()
        threshold = calibrate(p, y)
        metrics |= {f"val_{k}_at_0.5": v for k, v in error_rates(p, y, 0.5).items()}
        metrics |= {f"val_{k}_calibrated": v for k, v in error_rates(p, y, threshold).items()}
    train_cfg = {
        "epochs": epochs,
        "batch": batch,
        "lr": lr,
        "seed": seed,
        "val_fraction": val_fraction,
        "val_ids": [samples.ids[i] for i in val_idx],
    }
    return net, replace(spec, threshold=threshold, metrics=metrics, train=train_cfg)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil success train", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root",
        required=True,
        type=Path,
        help="store root or any folder of episode files (read offline)",
    )
    p.add_argument(
        "--out", type=Path, help="checkpoint path (default ROOT/success/TASK.safetensors)"
    )
    p.add_argument("--task", default="Lift")
    p.add_argument("--camera", default="agentview", help="camera name (with or without _image)")
    p.add_argument("--frames", type=int, default=2, help="last frames the classifier sees")
    p.add_argument("--image-size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    p.add_argument("--labels", choices=("env", "human", "auto"), default="auto")
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    camera = args.camera if args.camera.endswith("_image") else f"{args.camera}_image"
    spec = ClassifierSpec(camera=camera, n_frames=args.frames, image_hw=tuple(args.image_size))
    out = args.out or args.root / "success" / f"{args.task}.safetensors"
    try:
        samples = load_samples(StoreRoot(args.root), spec, task=args.task, labels=args.labels)
        net, spec = train_classifier(
            samples,
            spec,
            val_fraction=args.val_fraction,
            epochs=args.epochs,
            batch=args.batch,
            lr=args.lr,
            seed=args.seed,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"autoil success train: {exc}", file=sys.stderr)
        return 2
    sidecar = save_classifier(out, net, spec)
    summary = {
        "out": str(Path(out).with_suffix(".safetensors")),
        "n": len(samples.ids),
        "successes": int(samples.y.sum()),
        "threshold": spec.threshold,
        "version": sidecar["sha256"][:12],
        **spec.metrics,
    }
    print(json.dumps(summary))
    return 0
