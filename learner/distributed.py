"""Data-parallel training under ``torchrun``: W processes, one global batch, the result of one.

``torchrun --nproc-per-node W -m autoil.cli train ...`` (or across hosts with ``--nnodes`` and a
rendezvous endpoint) starts W copies of the training loop; :func:`from_env` reads torchrun's
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` and joins the process group (gloo on CPU, NCCL on
GPUs, each process on GPU ``LOCAL_RANK``). What stays exactly as in one process:

* **the global batch**: every rank draws the same ``train.batch_size`` window ids from the same
  seeded mixture sampler and takes its own contiguous rows of them (``batch_size`` must divide
  by W), and the diffusion noise and timesteps are drawn for the global batch and sliced the
  same way (``DiffusionPolicy.compute_loss(rows=...)``): rank r computes exactly the rows of
  the one-process batch;
* **the gradient**: after each backward the ranks' gradients are averaged (one all-reduce of
  a flat buffer), which is the gradient of the global batch's mean loss;
* **the weights, the optimiser and the EMA**: rank 0's initial (or resumed) state is broadcast,
  after which every rank applies identical updates;
* **the files**: only rank 0 writes checkpoints, training state and metrics, and only rank 0
  reads a resumable state (the others get it broadcast), so the ranks need no shared disk.

Only the summation order of the reduced gradients differs from one process: the loss
trajectories agree to float rounding (tests/learner/test_distributed.py states the tolerance).
Diffusion Policy only for now; other algorithms are refused in words.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from bus.errors import ConfigError


@dataclass(frozen=True)
class Dist:
    """This process's place in the group (a single process: rank 0 of 1, inactive)."""

    rank: int = 0
    world: int = 1

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that reads and writes files and logs."""
        return self.rank == 0

    def rows(self, batch_size: int) -> tuple[int, int]:
        """[lo, hi) of this rank's rows of a global batch."""
        if batch_size % self.world:
            raise ConfigError(
                f"train.batch_size = {batch_size} does not divide by the "
                f"{self.world} processes of torchrun"
            )
        per = batch_size // self.world
        return self.rank * per, (self.rank + 1) * per

    def mean_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """Average ``params``' gradients over the ranks (in place)."""
        import torch.distributed as tdist

        grads = [p.grad for p in params if p.grad is not None]
        if len(grads) != len(params):
            raise RuntimeError("a parameter got no gradient on this rank")
        flat = torch.cat([g.reshape(-1) for g in grads])
        tdist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def mean(self, value: float, device: torch.device) -> float:
        """The mean of ``value`` over the ranks."""
        import torch.distributed as tdist

        t = torch.tensor([value], dtype=torch.float64, device=device)
        tdist.all_reduce(t)
        return float(t.item()) / self.world

    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers into every rank's ``module``."""
        import torch.distributed as tdist

        for t in [*module.parameters(), *module.buffers()]:
            tdist.broadcast(t.data, 0)

    def broadcast_object(self, obj: Any) -> Any:
        """Rank 0's ``obj`` (picklable) on every rank."""
        import torch.distributed as tdist

        box = [obj if self.main else None]
        tdist.broadcast_object_list(box, 0)
        return box[0]


def env_rank() -> int:
    """This process's rank as torchrun sets it (0 outside torchrun)."""
    return int(os.environ.get("RANK", "0"))


def from_env(device: torch.device) -> Dist:
    """The process group torchrun describes in the environment (none: a single process)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as tdist

    rank = env_rank()
    if not tdist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        tdist.init_process_group(backend)
    return Dist(rank, world)


def local_device(device: torch.device) -> torch.device:
    """Under torchrun on GPUs: this process's own GPU (``LOCAL_RANK``)."""
    if device.type == "cuda" and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device
