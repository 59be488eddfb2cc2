"""Exponential moving average of a model's weights with Diffusion Policy's warm-up.

decay(step) = clip(1 - (1 + step / inv_gamma) ** -power, min_value, max_value), with
decay = 0 at the first update (step counted from 0, ``update_after_step`` skipped). Parameters
without gradients and buffers are copied, not averaged. The EMA copy is what is evaluated and saved.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Holds ``averaged`` (a frozen deep copy of the model) and updates it with ``step(model)``."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        max_value: float = 0.9999,
        min_value: float = 0.0,
        inv_gamma: float = 1.0,
        update_after_step: int = 0,
    ):
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_value, self.min_value = power, max_value, min_value
        self.inv_gamma, self.update_after_step = inv_gamma, update_after_step
        self.optimization_step = 0

    def decay(self, optimization_step: int) -> float:
        step = max(0, optimization_step - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        d = self.decay(self.optimization_step)
        for p, q in zip(model.parameters(), self.averaged.parameters()):
            if p.requires_grad:
                q.mul_(d).add_(p.detach().to(q.dtype), alpha=1 - d)
            else:
                q.copy_(p.detach())
        for b, c in zip(model.buffers(), self.averaged.buffers()):
            c.copy_(b)
        self.optimization_step += 1
