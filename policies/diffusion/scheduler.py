"""DDPM noise schedule, forward noising, and DDPM / DDIM reverse steps (epsilon prediction).

Matches the semantics of ``diffusers``' DDPMScheduler / DDIMScheduler as Diffusion Policy
configures them: ``squaredcos_cap_v2`` betas (Nichol & Dhariwal's cosine schedule, capped at
0.999), ``fixed_small`` variance for DDPM, eta = 0 for DDIM, the predicted x0 clipped to
[-1, 1], "leading" spacing of inference timesteps (t = i * N // n, descending), and
alpha_prod = 1 before step 0.
"""

from __future__ import annotations

import math

import torch

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")


def make_betas(
    n: int, schedule: str = "squaredcos_cap_v2", beta_start: float = 1e-4, beta_end: float = 0.02
) -> torch.Tensor:
    """(n,) float64 betas of the named schedule."""
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, n, dtype=torch.float64)
    if schedule != "squaredcos_cap_v2":
        raise ValueError(f"beta schedule must be one of {BETA_SCHEDULES}, got {schedule!r}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float64)


class NoiseScheduler:
    """Diffusion over K = ``num_train_timesteps`` steps; ``step`` runs one reverse update.

    All tensors it returns have the dtype and device of its inputs. Not an ``nn.Module``: it
    holds no learnt state, only the schedule.
    """

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        clip_sample: bool = True,
    ):
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        betas = make_betas(num_train_timesteps, beta_schedule)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)  # float64, (K,)

    def _acp(self, t: torch.Tensor | int, like: torch.Tensor) -> torch.Tensor:
        """alpha_prod at ``t`` (1 where t < 0), shaped to broadcast against ``like`` (B,...)."""
        t = torch.as_tensor(t).reshape(-1).cpu()
        acp = torch.where(t >= 0, self.alphas_cumprod[t.clamp(min=0)], torch.ones(()))
        return acp.to(like.device, like.dtype).reshape(-1, *([1] * (like.ndim - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x0): sqrt(acp_t) x0 + sqrt(1 - acp_t) noise; x0, noise (B,...), t (B,)."""
        acp = self._acp(t, x0)
        return acp.sqrt() * x0 + (1 - acp).sqrt() * noise

    def timesteps(self, n_steps: int) -> list[int]:
        """The n inference timesteps, descending: t = i * (K // n) for i = n-1 .. 0."""
        if not 1 <= n_steps <= self.num_train_timesteps:
            raise ValueError(f"inference steps must lie in [1, {self.num_train_timesteps}]")
        ratio = self.num_train_timesteps // n_steps
        return [i * ratio for i in reversed(range(n_steps))]

    def _x0(self, eps: torch.Tensor, t: int, x: torch.Tensor) -> torch.Tensor:
        acp = self._acp(t, x)
        x0 = (x - (1 - acp).sqrt() * eps) / acp.sqrt()
        return x0.clamp(-1, 1) if self.clip_sample else x0

    def step(
        self,
        eps: torch.Tensor,
        t: int,
        x: torch.Tensor,
        n_steps: int,
        method: str = "ddpm",
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """x_t -> x_prev one reverse step (prev = t - K // n_steps) with ``method`` ddpm | ddim."""
        prev = t - self.num_train_timesteps // n_steps
        acp_t, acp_prev = self._acp(t, x), self._acp(prev, x)
        x0 = self._x0(eps, t, x)
        if method == "ddim":  # eta = 0: deterministic
            return acp_prev.sqrt() * x0 + (1 - acp_prev).sqrt() * eps
        if method != "ddpm":
            raise ValueError(f"sampling method must be ddpm or ddim, got {method!r}")
        alpha_t = acp_t / acp_prev
        beta_t = 1 - alpha_t
        mean = (acp_prev.sqrt() * beta_t * x0 + alpha_t.sqrt() * (1 - acp_prev) * x) / (1 - acp_t)
        if t <= 0:
            return mean
        var = ((1 - acp_prev) / (1 - acp_t) * beta_t).clamp(min=1e-20)
        noise = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
        return mean + var.sqrt() * noise
