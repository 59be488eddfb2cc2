"""The learner service end to end with real processes: store, learner, a learned actor.

Two synthetic demonstrations are committed to the store; a train request makes the learner fetch
the store's episodes over the bus, train a tiny policy, upload and announce it; the actor (already
running, waiting) swaps it in; a second request (finetune) produces v2 and the same actor process
swaps again without restarting.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from bus.config import BusConfig
from bus.messages import TrainRequest, TrainResult
from bus.session import Bus
from episodes import store_client as sc
from episodes.synthetic import synthetic_episode
from tests.conftest import REPO, Procs, free_port, read_until, wait_for

TINY = """
[policy]
name = "tiny-lift"
down_dims = [16, 32]
diffusion_step_embed_dim = 16
sampler = "ddim"
num_inference_steps = 2
[train]
steps = 4
batch_size = 16
lr_warmup_steps = 2
log_every = 2
[data]
mixture = "aggregate"
[actor]
horizon = 40  # an untrained policy's episodes run to the horizon: keep them short
[learner]
node_id = "learner-t"
"""


def autoil(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "autoil.cli", *args],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=timeout_s,
    )


def train(bus: Bus, request_id: str, round_: int, mode: str = "scratch") -> TrainResult:
    done = threading.Event()
    results: list[TrainResult] = []
    bus.subscribe(
        bus.keys.train_result(request_id),
        TrainResult,
        lambda _k, r: (results.append(r), done.set()),
    )
    ack = bus.query(
        bus.keys.train_request(),
        TrainRequest(request_id=request_id, policy="tiny-lift", round=round_, mode=mode),
        TrainResult,
        timeout_s=30,
    )
    assert ack.ok and ack.reason == "queued", ack
    assert done.wait(240), "no train result"
    return results[0]


def test_train_announce_and_hot_swap(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    root = tmp_path / "store"
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    procs.store(str(root), ep)
    with Bus(BusConfig(connect=(ep,)), "test", "t0") as bus:
        send_demos(bus, "demo")
    procs.learner(str(cfg), str(tmp_path / "learner"), ep)
    # --config: TINY's [actor] horizon, or the untrained policy's episodes run 200 steps
    actor = procs.start(
        "-m",
        "autoil.cli",
        "actor",
        "--cell",
        "cell-l",
        "--env",
        "Lift",
        "--policy",
        "learned",
        "--checkpoint-policy",
        "tiny-lift",
        "--episodes",
        "0",
        "--config",
        str(cfg),
        "--connect",
        ep,
        "--spool",
        str(tmp_path / "actor-spool"),
        wait_for="waiting for a checkpoint",
    )
    with Bus(BusConfig(connect=(ep,)), "test", "t") as bus:
        # peers find each other through the store (gossip)
        wait_for(
            lambda: ("learner", "learner-t") in bus.alive(),
            30,
            "the learner on the bus",
            poll_s=0.2,
        )
        r1 = train(bus, "req-1", 0)
        assert r1.ok and r1.version.startswith("tiny-lift-"), r1
        lines: list[str] = []
        assert read_until(actor, f"-> {r1.version}", 120, lines), "".join(lines)
        assert read_until(actor, "episode 1 ", 120, lines), "".join(lines)
        r2 = train(bus, "req-2", 1, mode="finetune")
        assert r2.ok and r2.version != r1.version
        assert read_until(actor, f"{r1.version} -> {r2.version}", 180, lines), "".join(lines)
        assert read_until(actor, "success=", 180, lines), "".join(lines)  # v2's episode ended
    actor.terminate()
    actor.wait(60)
    rows = [
        json.loads(x)
        for x in autoil("episodes", "list", "--root", str(root), "--json").stdout.splitlines()
    ]
    auto = [r for r in rows if r["source"] == "autonomous"]
    assert {r["policy_version"] for r in auto} >= {r1.version, r2.version}
    assert all(r["cell"] == "cell-l" for r in auto)


def send_demos(bus: Bus, prefix: str, n: int = 2) -> None:
    """Commit ``n`` synthetic human demonstrations of Lift's shape (the low-dim keys the policy
    reads, float32 like the cell's) to the store. What these tests check is what the learner
    and the actor do with committed episodes, not where they came from; sending them from here
    costs no simulator process (``autoil demo``: ~10 CPU-s to start)."""
    sc.wait_for_store(bus, 30)
    for i in range(n):
        ep = lift_shaped(synthetic_episode(f"{prefix}-{i:03d}", 40, seed=i, source="human"), i)
        ack = sc.send_episode(bus, ep, steps_per_chunk=20)
        assert ack.status == "committed", ack


def lift_shaped(ep, seed: int):
    """A synthetic episode with the low-dim keys of Lift that the policy reads (a 10-D
    ``object``), float32 like the cell's."""
    n = ep.meta.n_steps
    obs = {**ep.steps.obs, "object": np.random.default_rng(seed).standard_normal((n, 10))}
    obs = {k: v.astype(np.float32) for k, v in obs.items()}
    return replace(ep, steps=replace(ep.steps, obs=obs))


def test_trains_by_itself_when_enough_new_episodes_are_in(procs: Procs, tmp_path: Path) -> None:
    from bus.messages import CheckpointAnnouncement

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY + "auto_train_every = 2\nauto_train_check_s = 1.0\n")
    procs.store(str(tmp_path / "store"), ep)
    procs.learner(str(cfg), str(tmp_path / "learner"), ep)
    with Bus(BusConfig(connect=(ep,)), "test", "t2") as bus:
        got = threading.Event()
        bus.subscribe(
            bus.keys.checkpoint("tiny-lift"), CheckpointAnnouncement, lambda _k, _m: got.set()
        )
        send_demos(bus, "auto-train")
        assert got.wait(180), "the learner did not train on its own"
