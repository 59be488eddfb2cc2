"""Success detection: tagging latency through a real store + success service, detector error.

    PYTHONPATH=. python bench/success_detectors.py [--data 'DIR/*/*.mcap'] [--max-episodes N]
                                                   [--latency-detector pixel] [--epochs 20]

Data: real robosuite Lift episodes from ``autoil demo`` (scripted operator at mixed qualities so
that failures exist; agentview 64x64), e.g. made with
``autoil demo --env Lift --episodes 75 --quality Q --seed S --cameras agentview --image-size 64 64``
for Q in 0.1 0.2 0.35 0.7. Ground truth = the simulator's ``env_success``.

1. Latency: an ``autoil store`` and an ``autoil success --detector Lift=NAME`` subprocess on
   loopback; this process sends every episode with ``send_episode`` (one at a time) and records,
   on its own clock, the commit event and the tag of each: latency = tag received - commit event
   received (p50/p99), plus the service's own ``latency_s`` (commit time -> tag sent).
2. Pixel rule error: ``success.audit`` of the tags the service published (Lift pixel rule with
   the default [success.pixel.Lift]) against env ground truth: FP/FN counts and rates.
3. Classifier: a held-out test set (30%, by episode id hash) is set aside; ``train_classifier``
   fits on the rest (its own 20% validation split calibrates the threshold); reported: validation
   error (at 0.5 and calibrated) and test FP/FN of the calibrated classifier. Also the pixel
   rule's error on the same test set, for a side-by-side figure.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bus.config import BusConfig
from bus.messages import EpisodeCommitted, Tag
from bus.session import Bus
from episodes.format import read_episode
from episodes.store_client import send_episode
from success.audit import audit, confusion
from success.classifier_model import ClassifierSpec
from success.config import PixelRuleConfig, SuccessConfig
from success.detectors.pixel import PixelRule
from success.store_root import StoreRoot
from success.train import Samples, error_rates, load_samples, probabilities, train_classifier
from tests.conftest import REPO, free_port


def start(args: list[str], wait_for: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "autoil.cli", *args],
        cwd=REPO,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if wait_for in line:
            return proc
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"autoil {args[0]} did not start")


def latency_run(files: list[Path], root: Path, detector: str) -> dict:
    """Send every file through a store subprocess; commit event -> tag latencies (ms)."""
    port, fleet = free_port(), "bench-success"
    ep = f"tcp/127.0.0.1:{port}"
    store = start(["store", "--root", str(root), "--listen", ep, "--fleet", fleet], "serving")
    success = start(
        ["success", "--connect", ep, "--fleet", fleet, "--detector", f"Lift={detector}"], "tagging"
    )
    commits: dict[str, float] = {}
    tags: dict[str, tuple[float, Tag]] = {}
    try:
        with Bus(BusConfig(connect=(ep,), fleet=fleet, query_timeout_s=30), "bench", "b") as bus:
            bus.subscribe(
                bus.keys.committed_all(),
                EpisodeCommitted,
                lambda _k, m: commits.setdefault(m.meta.episode_id, time.monotonic()),
            )
            bus.subscribe(
                bus.keys.tags_all(),
                Tag,
                lambda _k, t: tags.setdefault(t.episode_id, (time.monotonic(), t)),
            )
            time.sleep(1.0)
            for path in files:
                episode = read_episode(path)
                assert send_episode(bus, episode).status == "committed"
                deadline = time.monotonic() + 30  # one at a time: latency without queueing
                while episode.meta.episode_id not in tags and time.monotonic() < deadline:
                    time.sleep(0.001)
            time.sleep(1.0)  # let the store record the last tags
    finally:
        for proc in (success, store):
            proc.terminate()
            proc.wait(timeout=20)
    lat = np.array([(tags[i][0] - commits[i]) * 1e3 for i in commits if i in tags])
    svc = np.array([tags[i][1].latency_s * 1e3 for i in tags])
    return {
        "n": len(lat),
        "missing": len(commits) - len(lat),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "service_p50_ms": float(np.percentile(svc, 50)),
        "service_p99_ms": float(np.percentile(svc, 99)),
    }


def is_test(episode_id: str) -> bool:
    return int(hashlib.sha256(episode_id.encode()).hexdigest()[:8], 16) % 10 < 3


def subset(s: Samples, keep: np.ndarray) -> Samples:
    return Samples(tuple(s.ids[i] for i in keep), s.x[keep], s.y[keep])


def classifier_run(root: StoreRoot, epochs: int) -> dict:
    spec = ClassifierSpec(camera="agentview_image", n_frames=2, image_hw=(64, 64))
    samples = load_samples(root, spec, task="Lift", labels="env")
    test = np.array([is_test(i) for i in samples.ids])
    t0 = time.monotonic()
    net, spec = train_classifier(subset(samples, np.flatnonzero(~test)), spec, epochs=epochs)
    train_s = time.monotonic() - t0
    test_s = subset(samples, np.flatnonzero(test))
    p = probabilities(net, test_s.x)
    rule = PixelRule(PixelRuleConfig())
    refs = {r.episode_id: r for r in root.episodes("Lift")}
    pixel_pairs = [
        (rule.detect(root.read(refs[i]))[0], bool(y)) for i, y in zip(test_s.ids, test_s.y.tolist())
    ]
    return {
        "n_trainval": int((~test).sum()),
        "n_test": int(test.sum()),
        "train_s": train_s,
        "threshold": spec.threshold,
        **{k: v for k, v in spec.metrics.items() if k.startswith("val_")},
        "test_calibrated": error_rates(p, test_s.y.numpy(), spec.threshold),
        "test_at_0.5": error_rates(p, test_s.y.numpy(), 0.5),
        "pixel_on_test": confusion(pixel_pairs),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="/tmp/success_data/bench/*/*.mcap")
    p.add_argument("--max-episodes", type=int, default=400)
    p.add_argument("--latency-detector", default="pixel", choices=("env", "pixel"))
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--dir", type=Path, help="work directory (default: a temp dir)")
    args = p.parse_args()
    torch.set_num_threads(2)
    files = [Path(f) for f in sorted(glob.glob(args.data))][: args.max_episodes]
    if not files:
        print(f"no episodes match {args.data}", file=sys.stderr)
        return 2
    work = args.dir or Path(tempfile.mkdtemp(prefix="bench-success-"))
    lat = latency_run(files, work / "store", args.latency_detector)
    root = StoreRoot(work / "store")
    truths = [r.env_success for r in root.episodes("Lift")]
    print(
        f"data: {len(truths)} Lift episodes, {sum(truths)} successes "
        f"({100 * sum(truths) / len(truths):.0f}%), {args.data}"
    )
    print(
        f"tagging latency ({args.latency_detector}, commit event -> tag at the subscriber): "
        f"p50 {lat['p50_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms over {lat['n']} "
        f"(service-side p50 {lat['service_p50_ms']:.1f} ms)"
    )
    pixel = audit(root, args.latency_detector, SuccessConfig(), truth="env")
    print(
        f"{args.latency_detector} tags vs env: FP {pixel['fp']}/{pixel['fp'] + pixel['tn']} "
        f"({pixel['fp_rate']:.3f}), FN {pixel['fn']}/{pixel['fn'] + pixel['tp']} "
        f"({pixel['fn_rate']:.3f}), errors {pixel['errors']}"
    )
    clf = classifier_run(root, args.epochs)
    t = clf["test_calibrated"]
    print(
        f"classifier: val error {clf['val_error_at_0.5']:.3f} at 0.5, "
        f"{clf['val_error_calibrated']:.3f} calibrated (thr {clf['threshold']:.3f}); "
        f"test ({clf['n_test']}) error {t['error']:.3f}, FP {t['fp']} ({t['fp_rate']:.3f}), "
        f"FN {t['fn']} ({t['fn_rate']:.3f}); train {clf['train_s']:.0f} s"
    )
    pt = clf["pixel_on_test"]
    print(f"pixel on the same test set: error {pt['error']:.3f}, FP {pt['fp']}, FN {pt['fn']}")
    print(json.dumps({"latency": lat, "pixel_audit": pixel, "classifier": clf}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
