"""ACT (Action Chunking with Transformers, Zhao et al. 2023), written from scratch.

A conditional VAE whose decoder is the policy:

- **CVAE encoder** (training only): a transformer encoder over ``[CLS, state, a_1..a_k]`` (each
  projected to ``dim_model``, plus fixed sinusoidal positions); the CLS output gives the latent's
  mean and log-variance (``latent_dim``), sampled with the reparameterisation trick. At inference
  the latent is 0 (the prior's mean).
- **Policy**: a transformer encoder over ``[latent, state, image tokens...]`` — low-dim state by a
  linear projection; each camera by a ResNet-18 trunk (this project's, no torchvision) whose
  feature map goes through a 1x1 conv to ``dim_model`` tokens with 2-D sinusoidal positions — and
  a transformer decoder whose ``chunk_size`` learned queries attend to it; a linear head maps
  each query's output to an action. Positions are added to queries and keys in every layer, as
  in DETR, which ACT builds on.
- **Loss**: L1 between predicted and demonstrated chunks (padded steps past an episode's end
  masked out) + ``kl_weight`` x KL(q(z | s, a) || N(0, I)).

Every decoder layer is used: the output is the *last* layer's (after the final LayerNorm). The
widely copied reference (tonyzhaozh/act) builds a 7-layer decoder that returns every layer's
output and reads index 0, the *first* layer's, so its other six layers get no gradient and do
nothing; LeRobot's port keeps one decoder layer for that reason. Here ``n_decoder_layers`` layers
all compute the output; set it to 1 to match what the reference effectively runs.

Shapes: state (B, Ds) float (normalised by the caller); images {key: (B, 3, H, W) float in
[-1, 1]}; actions (B, k, Da); pad (B, k) bool, True where the step is padding.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from policies.diffusion.vision import ResNet18Trunk


@dataclass(frozen=True)
class ACTModelConfig:
    """The network's sizes (the reference's defaults, but for the chunk: the study's 16)."""

    chunk_size: int = 16
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 7
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    feedforward_activation: str = "relu"

    def __post_init__(self) -> None:
        if self.dim_model % self.n_heads:
            raise ValueError(
                f"dim_model {self.dim_model} is not divisible by n_heads {self.n_heads}"
            )
        for name in (
            "chunk_size",
            "n_encoder_layers",
            "n_decoder_layers",
            "n_vae_encoder_layers",
            "latent_dim",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.feedforward_activation not in ("relu", "gelu"):
            raise ValueError("feedforward_activation must be 'relu' or 'gelu'")


def sinusoid_1d(n: int, dim: int) -> torch.Tensor:
    """(n, dim) fixed sinusoidal position table (Vaswani et al.)."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(dim, dtype=torch.float64)[None, :]
    angle = pos / torch.pow(10_000.0, 2 * torch.div(i, 2, rounding_mode="floor") / dim)
    table = torch.where(i.long() % 2 == 0, torch.sin(angle), torch.cos(angle))
    return table.float()


def sinusoid_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """(h * w, dim) 2-D positions: half the channels encode the row, half the column (DETR's
    normalised sine embedding, scale 2 pi)."""
    half = dim // 2
    ys = (torch.arange(h, dtype=torch.float32) + 1) / (h + 1e-6) * 2 * math.pi
    xs = (torch.arange(w, dtype=torch.float32) + 1) / (w + 1e-6) * 2 * math.pi
    freq = 10_000.0 ** (2 * (torch.arange(half) // 2) / half)

    def enc(v: torch.Tensor) -> torch.Tensor:
        a = v[:, None] / freq[None]
        return torch.stack([a[:, 0::2].sin(), a[:, 1::2].cos()], dim=2).flatten(1)

    y, x = enc(ys), enc(xs)  # (h, half), (w, half)
    return torch.cat([y[:, None].expand(h, w, half), x[None].expand(h, w, half)], dim=2).reshape(
        h * w, 2 * half
    )


class _FFN(nn.Module):
    def __init__(self, cfg: ACTModelConfig):
        super().__init__()
        self.lin1 = nn.Linear(cfg.dim_model, cfg.dim_feedforward)
        self.lin2 = nn.Linear(cfg.dim_feedforward, cfg.dim_model)
        self.drop = nn.Dropout(cfg.dropout)
        self.act = F.relu if cfg.feedforward_activation == "relu" else F.gelu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin2(self.drop(self.act(self.lin1(x))))


class EncoderLayer(nn.Module):
    """Post-norm self-attention layer with positions added to queries and keys."""

    def __init__(self, cfg: ACTModelConfig):
        super().__init__()
        self.attn = nn.MultiheadAttention(cfg.dim_model, cfg.n_heads, dropout=cfg.dropout)
        self.ffn = _FFN(cfg)
        self.norm1, self.norm2 = nn.LayerNorm(cfg.dim_model), nn.LayerNorm(cfg.dim_model)
        self.drop1, self.drop2 = nn.Dropout(cfg.dropout), nn.Dropout(cfg.dropout)

    def forward(
        self, x: torch.Tensor, pos: torch.Tensor, pad: torch.Tensor | None = None
    ) -> torch.Tensor:
        q = x + pos
        x = self.norm1(x + self.drop1(self.attn(q, q, x, key_padding_mask=pad)[0]))
        return self.norm2(x + self.drop2(self.ffn(x)))


class DecoderLayer(nn.Module):
    """Post-norm self-attention over the queries, cross-attention to the encoder's memory."""

    def __init__(self, cfg: ACTModelConfig):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(cfg.dim_model, cfg.n_heads, dropout=cfg.dropout)
        self.cross_attn = nn.MultiheadAttention(cfg.dim_model, cfg.n_heads, dropout=cfg.dropout)
        self.ffn = _FFN(cfg)
        self.norms = nn.ModuleList(nn.LayerNorm(cfg.dim_model) for _ in range(3))
        self.drops = nn.ModuleList(nn.Dropout(cfg.dropout) for _ in range(3))

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        query_pos: torch.Tensor,
        memory_pos: torch.Tensor,
    ) -> torch.Tensor:
        q = x + query_pos
        x = self.norms[0](x + self.drops[0](self.self_attn(q, q, x)[0]))
        x = self.norms[1](
            x + self.drops[1](self.cross_attn(x + query_pos, memory + memory_pos, memory)[0])
        )
        return self.norms[2](x + self.drops[2](self.ffn(x)))


class ACTModel(nn.Module):
    """The CVAE (see the module doc). ``image_keys``: the cameras, each (B, 3, H, W)."""

    def __init__(
        self, cfg: ACTModelConfig, state_dim: int, action_dim: int, image_keys: tuple[str, ...] = ()
    ):
        super().__init__()
        if state_dim < 1 and not image_keys:
            raise ValueError("ACT needs a low-dim state or at least one camera")
        self.cfg, self.state_dim, self.action_dim = cfg, state_dim, action_dim
        self.image_keys = tuple(image_keys)
        d, k = cfg.dim_model, cfg.chunk_size
        # CVAE encoder
        self.vae_cls = nn.Embedding(1, d)
        self.vae_state = nn.Linear(state_dim, d) if state_dim else None
        self.vae_action = nn.Linear(action_dim, d)
        self.vae_layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_vae_encoder_layers))
        self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
        n_vae = 1 + (1 if state_dim else 0) + k
        self.register_buffer("vae_pos", sinusoid_1d(n_vae, d)[:, None], persistent=False)
        # policy encoder inputs: latent, state, image tokens
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.state_in = nn.Linear(state_dim, d) if state_dim else None
        n_1d = 1 + (1 if state_dim else 0)
        self.pos_1d = nn.Embedding(n_1d, d)  # learned, as the reference's additional_pos_embed
        self.backbones = nn.ModuleDict(
            {key.replace(".", "_"): ResNet18Trunk() for key in self.image_keys}
        )
        self.image_proj = nn.Conv2d(512, d, 1) if self.image_keys else None
        self.encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers))
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.queries = nn.Embedding(k, d)
        self.head = nn.Linear(d, action_dim)

    def _latent(
        self, state: torch.Tensor | None, actions: torch.Tensor, pad: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = actions.shape[0]
        tokens = [self.vae_cls.weight[None].expand(b, -1, -1)]
        if self.vae_state is not None:
            tokens.append(self.vae_state(state)[:, None])
        tokens.append(self.vae_action(actions))
        x = torch.cat(tokens, dim=1).transpose(0, 1)  # (S, B, d)
        mask = None
        if pad is not None:
            lead = torch.zeros(b, x.shape[0] - pad.shape[1], dtype=torch.bool, device=pad.device)
            mask = torch.cat([lead, pad], dim=1)
        for layer in self.vae_layers:
            x = layer(x, self.vae_pos, mask)
        mu, logvar = self.vae_out(x[0]).chunk(2, dim=-1)
        return mu, logvar

    def forward(
        self,
        state: torch.Tensor | None,
        images: Mapping[str, torch.Tensor] | None = None,
        actions: torch.Tensor | None = None,
        pad: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """(predicted chunk (B, k, Da), (mu, logvar) when ``actions`` are given, else None)."""
        b = (state if state is not None else next(iter((images or {}).values()))).shape[0]
        dist = None
        if actions is not None:
            mu, logvar = self._latent(state, actions, pad)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
            dist = (mu, logvar)
        else:
            z = torch.zeros(b, self.cfg.latent_dim, device=self.queries.weight.device)
        tokens = [self.latent_in(z)[None]]
        if self.state_in is not None:
            tokens.append(self.state_in(state)[None])
        pos = [self.pos_1d.weight[:, None].expand(-1, b, -1)]
        for key in self.image_keys:
            fmap = self.image_proj(self.backbones[key.replace(".", "_")](images[key]))
            tokens.append(fmap.flatten(2).permute(2, 0, 1))  # (h*w, B, d)
            table = sinusoid_2d(fmap.shape[2], fmap.shape[3], self.cfg.dim_model)
            pos.append(table.to(fmap.device, fmap.dtype)[:, None].expand(-1, b, -1))
        x, pos_all = torch.cat(tokens), torch.cat(pos)
        for layer in self.encoder:
            x = layer(x, pos_all)
        query_pos = self.queries.weight[:, None].expand(-1, b, -1)
        out = torch.zeros_like(query_pos)
        for layer in self.decoder:
            out = layer(out, x, query_pos, pos_all)
        return self.head(self.decoder_norm(out)).transpose(0, 1), dist


def act_loss(
    pred: torch.Tensor,
    actions: torch.Tensor,
    pad: torch.Tensor | None,
    dist: tuple[torch.Tensor, torch.Tensor],
    kl_weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L1 over the real (unpadded) steps + kl_weight x KL to N(0, I) (summed over latent dims,
    averaged over the batch, as the reference does)."""
    l1 = (pred - actions).abs()
    if pad is not None:
        keep = (~pad)[..., None].to(l1.dtype)
        l1 = (l1 * keep).sum() / (keep.sum() * l1.shape[-1]).clamp_min(1.0)
    else:
        l1 = l1.mean()
    mu, logvar = dist
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
    loss = l1 + kl_weight * kl
    return loss, {"l1": float(l1.detach()), "kl": float(kl.detach())}
