"""The learner service under ``torchrun``: rank 0 serves the bus, every rank trains.

    torchrun --nproc-per-node W -m autoil.cli learner --config C.toml --work-dir DIR ...
    (across hosts: torchrun's --nnodes / --rdzv-endpoint, one copy per GPU)

Rank 0 is the service exactly as a single process is: it alone joins the bus, answers training
requests, syncs episodes from the store, computes novelty weights, uploads and announces. For
each training it hands the other ranks what the training reads — the experiment, the window
dataset (episodes included), the novelty weights and a fine-tuning parent's bytes — in one
broadcast over the process group, so they need neither the bus nor a shared disk; then all W
processes run :func:`learner.train.train` as one data-parallel group (learner.distributed: one
global batch, averaged gradients, rank 0's state; the trajectory of one process). Ranks > 0
run :func:`follow` and never touch the bus.

Between trainings rank 0 broadcasts a keep-alive every ``KEEPALIVE_S`` (the process group's
collectives time out, after 30 minutes by default, and a learner may idle longer between
rounds), and at shutdown a
stop, on which the followers exit 0. A check that fails in ``train`` (a batch that does not
divide by W, another algorithm than Diffusion Policy) fails on every rank alike, and every rank
goes on to the next request; a rank that dies takes the group with it (torchrun ends the rest).
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from learner.dataset import WindowDataset
from learner.distributed import Dist, from_env, local_device
from learner.train import ExperimentConfig, TrainResult, pick_device, train

log = logging.getLogger("autoil.learner")

KEEPALIVE_S = 60.0
STOP, IDLE = "stop", "idle"


class Group:
    """Rank 0's side: run trainings on every rank of the group (one process: just train)."""

    def __init__(self, dist: Dist):
        self.dist = dist
        self._last = time.monotonic()

    def train(
        self,
        exp: ExperimentConfig,
        dataset: WindowDataset,
        out: Path,
        weight: Any,
        log_fn: Callable[[dict[str, float]], None],
    ) -> TrainResult:
        if self.dist.active:
            parent = exp.train.init_checkpoint
            blob = Path(parent).read_bytes() if parent else b""
            self.dist.broadcast_object(("train", exp, dataset, weight, blob))
            self._last = time.monotonic()
        return train(exp, dataset, out, sample_weight=weight, progress=False, log=log_fn)

    def idle(self) -> None:
        """Between requests: a keep-alive to the followers now and then."""
        if self.dist.active and time.monotonic() - self._last >= KEEPALIVE_S:
            self.dist.broadcast_object((IDLE,))
            self._last = time.monotonic()

    def close(self) -> None:
        """At shutdown: the followers exit."""
        if self.dist.active:
            self.dist.broadcast_object((STOP,))


def join(exp: ExperimentConfig) -> Dist:
    """This process's place in torchrun's group (inactive outside torchrun)."""
    return from_env(local_device(pick_device(exp.train.device)))


def follow(dist: Dist, scratch: Path) -> int:
    """A rank > 0: train what rank 0 broadcasts until it says stop. Nothing is written but a
    fine-tuning parent's bytes into ``scratch``; rank 0 keeps the files. SIGTERM/SIGINT end a
    follower at once (it holds nothing to save, and a wait inside a collective would not see a
    flag): torchrun's shutdown reaches it even when rank 0 is gone."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    trained = 0
    while True:
        job = dist.broadcast_object(None)
        if job[0] == STOP:
            log.info("rank %d: rank 0 stopped the group after %d training(s)", dist.rank, trained)
            return 0
        if job[0] == IDLE:
            continue
        _, exp, dataset, weight, blob = job
        if blob:  # the parent lives on rank 0's disk: a copy of its bytes here
            scratch.mkdir(parents=True, exist_ok=True)
            path = scratch / "parent.safetensors"
            path.write_bytes(blob)
            exp = replace(exp, train=replace(exp.train, init_checkpoint=str(path)))
        try:
            train(exp, dataset, scratch / "run", sample_weight=weight, progress=False)
        except (ConfigError, ValueError) as exc:  # rank 0 failed the same check: it reports
            log.error("rank %d: training failed: %s", dist.rank, exc)
        trained += 1
