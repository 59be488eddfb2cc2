"""The 1-D temporal U-Net of Diffusion Policy (Chi et al., "ConditionalUnet1D").

Shapes: ``sample`` (B,T,Da) noisy action sequence, ``timestep`` (B,) diffusion step,
``global_cond`` (B, To*Do) flattened observation features -> predicted noise (B,T,Da).

Every residual block is two ``Conv1d(k) -> GroupNorm(n_groups) -> Mish`` blocks; between them the
condition (sinusoidal step embedding through an MLP, concatenated with ``global_cond``) is mapped
by ``Mish -> Linear`` to a per-channel FiLM scale and bias (or a bias only). A 1x1 convolution
carries the residual when the channel count changes. The encoder halves the time axis with
stride-2 convolutions after each level but the last; the decoder concatenates the skip
connection and doubles the time axis with ``ConvTranspose1d(4, 2, 1)``. As in the reference,
every decoder level upsamples (the reference's ``is_last`` test never fires there), so T must
be divisible by 2**(len(down_dims) - 1).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """(B,) step numbers -> (B, dim) embedding: [sin(t w_i), cos(t w_i)], w_i geometric."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError("the step embedding dimension must be even and >= 4")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32)
            * (-math.log(10000) / (half - 1))
        )
        arg = t.float()[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class Conv1dBlock(nn.Sequential):
    """(B,Cin,T) -> (B,Cout,T): Conv1d(k, same padding) -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """(B,Cin,T), cond (B,Dc) -> (B,Cout,T) with FiLM conditioning between two conv blocks."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        cond_dim: int,
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(c_in, c_out, kernel_size, n_groups),
                Conv1dBlock(c_out, c_out, kernel_size, n_groups),
            ]
        )
        self.c_out = c_out
        self.cond_predict_scale = cond_predict_scale
        self.cond_encoder = nn.Sequential(
            nn.Mish(), nn.Linear(cond_dim, c_out * 2 if cond_predict_scale else c_out)
        )
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        film = self.cond_encoder(cond)
        if self.cond_predict_scale:
            scale, bias = film.view(film.shape[0], 2, self.c_out, 1).unbind(1)
            out = scale * out + bias
        else:
            out = out + film[:, :, None]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """Noise predictor eps(x_k, k, obs): (B,T,Da), (B,), (B,To*Do) -> (B,T,Da)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        dims = [input_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(
                c_in, c_out, cond_dim, kernel_size, n_groups, cond_predict_scale
            )

        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            down = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down_modules.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), down]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(in_out[1:]):
            up = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            self.up_modules.append(nn.ModuleList([block(c_out * 2, c_in), block(c_in, c_in), up]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size), nn.Conv1d(start, input_dim, 1)
        )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor
    ) -> torch.Tensor:
        x = sample.transpose(1, 2)  # B,Da,T
        t = timestep if torch.is_tensor(timestep) else torch.tensor([timestep])
        t = t.to(device=x.device).reshape(-1).expand(x.shape[0])
        cond = torch.cat([self.diffusion_step_encoder(t).to(global_cond.dtype), global_cond], -1)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid_modules:
            x = res(x, cond)
        for res1, res2, up in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)


def n_parameters(module: nn.Module) -> int:
    """Number of scalar parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())
