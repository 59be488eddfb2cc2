"""Data-parallel training (learner.distributed): ``torchrun`` with 2 gloo processes on CPU
trains exactly the one-process run with the same global batch, up to float rounding."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load, load_file

from autoil import cli
from bus.config import BusConfig
from bus.errors import ConfigError
from bus.session import Bus
from episodes import store_client as sc
from episodes.format import write_episode
from learner.distributed import Dist
from tests.conftest import REPO, Procs, free_port, wait_for
from tests.learner.test_novelty import POLICY, _episode
from tests.learner.test_service import TINY, send_demos
from tests.learner.test_service import train as service_train

CONFIG = f"""
[policy]
name = "ddp"
{POLICY}
[train]
steps = 8
batch_size = 16
lr = 3e-3
lr_warmup_steps = 2
log_every = 1
checkpoint_every = 0
num_threads = 1
[data]
mixture = "aggregate"
"""
LOSS_RTOL = 1e-4
"""Measured 2026-12-17: the two runs' losses differ by at most 9.5e-8 relative over the 8 steps
and the final weights by 2.4e-7 (the gradients are summed in another order); drawing each
rank's own diffusion noise instead of its rows of the global draw moved them by up to 0.2.
The bound leaves room for other CPUs' rounding."""


def test_two_gloo_processes_train_what_one_does(tmp_path):
    root = tmp_path / "eps"
    for i in range(4):
        ep = _episode(i, "human", 0.0)
        write_episode(root / f"{ep.meta.episode_id}.mcap", ep)
    config = tmp_path / "ddp.toml"
    config.write_text(CONFIG)
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    train = ["train", "--root", str(root), "--config", str(config), "--no-progress"]
    assert cli.main([*train, "--out", str(tmp_path / "one")]) == 0  # one process: this one
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            "-m",
            "autoil.cli",
            *train,
            "--out",
            str(tmp_path / "two"),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    curves = [
        [
            json.loads(x)["losses/train"]
            for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()
        ]
        for d in ("one", "two")
    ]
    assert len(curves[0]) == len(curves[1]) == 8
    np.testing.assert_allclose(curves[1], curves[0], rtol=LOSS_RTOL)
    assert curves[0][0] != curves[0][-1]  # it trained
    (one,), (two,) = (
        list((tmp_path / d / "checkpoints").glob("*.safetensors")) for d in ("one", "two")
    )
    a, b = load_file(one), load_file(two)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_the_global_batch_must_divide_by_the_processes():
    assert [Dist(r, 4).rows(16) for r in range(4)] == [(0, 4), (4, 8), (8, 12), (12, 16)]
    assert Dist().rows(7) == (0, 7) and not Dist().active and Dist(0, 2).main
    with pytest.raises(ConfigError, match="does not divide by the 2 processes"):
        Dist(1, 2).rows(15)


SERVICE = TINY.replace('node_id = "learner-t"', 'node_id = "learner-ddp"').replace(
    "steps = 4\n", "steps = 6\nnum_threads = 1\nlr = 3e-3\ncheckpoint_every = 0\n"
)


# long since 2 of 9 fresh-clone runs saw a request "unanswered in 30 s": it had ended at once, the
# learner's queryable not yet known to the client (Bus.query now waits for it; test_query_wait.py)
@pytest.mark.long
def test_the_learner_service_under_torchrun_trains_what_one_process_does(procs: Procs, tmp_path):
    """``torchrun --nproc-per-node 2 -m autoil.cli learner``: rank 0 serves the bus, both ranks
    train one request data-parallel; a one-process learner given the same request afterwards
    stores the same weights (to float rounding). SIGTERM ends both ranks."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "service.toml"
    cfg.write_text(SERVICE)
    procs.store(str(tmp_path / "store"), ep)
    learner = ["-m", "autoil.cli", "learner", "--config", str(cfg), "--connect", ep]
    with Bus(BusConfig(connect=(ep,)), "test", "t-ddp") as bus:
        send_demos(bus, "demo", n=3)
        ranks = procs.start(
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            *learner,
            "--work-dir",
            str(tmp_path / "two"),
            wait_for="serving policy 'tiny-lift' on 2 torchrun ranks",
            timeout_s=60,
        )
        node = ("learner", "learner-ddp")  # one learner on the bus (rank 0), reachable from here
        wait_for(lambda: node in bus.alive(), 30, "the torchrun learner on the bus", poll_s=0.2)
        two = service_train(bus, "r-two", 0)
        assert two.ok, two.reason
        ranks.send_signal(signal.SIGTERM)
        ranks.wait(60)  # rank 0 stops the group; rank 1 leaves its wait and exits
        wait_for(lambda: node not in bus.alive(), 30, "the torchrun learner gone", poll_s=0.2)
        one_proc = procs.start(*learner, "--work-dir", str(tmp_path / "one"), wait_for="serving")
        wait_for(lambda: node in bus.alive(), 30, "the one-process learner on the bus", poll_s=0.2)
        one = service_train(bus, "r-one", 0)
        assert one.ok, one.reason
        one_proc.send_signal(signal.SIGTERM)
        blobs = {r.version: sc.get_checkpoint(bus, f"tiny-lift.{r.version}") for r in (one, two)}
    assert two.metrics["losses/train"] == pytest.approx(one.metrics["losses/train"], rel=LOSS_RTOL)
    a, b = (load(blobs[r.version]) for r in (one, two))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)
    assert not (tmp_path / "two" / "rank-1" / "run").exists()  # rank 1 wrote nothing of its own
