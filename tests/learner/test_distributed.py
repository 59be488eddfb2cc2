"""Data-parallel training (learner.distributed): ``torchrun`` with 2 gloo processes on CPU
trains exactly the one-process run with the same global batch, up to float rounding."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file

from autoil import cli
from bus.errors import ConfigError
from episodes.format import write_episode
from learner.distributed import Dist
from tests.conftest import REPO
from tests.learner.test_novelty import POLICY, _episode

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
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc-per-node", "2", "-m", "autoil.cli", *train, "--out",
                          str(tmp_path / "two")], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    curves = [[json.loads(x)["losses/train"] for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
              for d in ("one", "two")]  # fmt: skip
    assert len(curves[0]) == len(curves[1]) == 8
    np.testing.assert_allclose(curves[1], curves[0], rtol=LOSS_RTOL)
    assert curves[0][0] != curves[0][-1]  # it trained
    (one,), (two,) = (list((tmp_path / d / "checkpoints").glob("*.safetensors")) for d in ("one", "two"))
    a, b = load_file(one), load_file(two)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_the_global_batch_must_divide_by_the_processes():
    assert [Dist(r, 4).rows(16) for r in range(4)] == [(0, 4), (4, 8), (8, 12), (12, 16)]
    assert Dist().rows(7) == (0, 7) and not Dist().active and Dist(0, 2).main
    with pytest.raises(ConfigError, match="does not divide by the 2 processes"):
        Dist(1, 2).rows(15)
