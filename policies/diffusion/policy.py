"""Diffusion Policy (Chi et al., CNN variant): observation encoder + ConditionalUnet1D + DDPM.

Notation: B batch, To = n_obs_steps, T = horizon, Ta = n_action_steps, Da = action dim,
Do = per-step observation feature dim. The policy owns its normaliser (fitted on the dataset,
"limits" mode) and exposes

* ``compute_loss(batch)``: batch {"obs": {key: (B,To,...)}, "action": (B,T,Da)} -> scalar loss
  (MSE between the U-Net's prediction and the noise added at a random diffusion step);
* ``predict_action(obs)``: {key: (B,To,...)} -> (B,Ta,Da), actions To-1 .. To-1+Ta-1 of the T
  predicted (the first one is executed at the time of the latest observation).

Observations condition the U-Net globally (FiLM): the To per-step features are flattened.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from bus.messages import PolicySpec
from policies.action_repr import ActionRepr
from policies.diffusion.normalizer import LinearNormalizer
from policies.diffusion.obs_encoder import ObsEncoder
from policies.diffusion.scheduler import NoiseScheduler
from policies.diffusion.unet import ConditionalUnet1D
from policies.interface import ObservedKeys

ALGORITHM = "diffusion"


@dataclass(frozen=True)
class DiffusionConfig(ObservedKeys):
    """The ``[policy]`` table: what the policy sees and how big it is."""

    name: str = "dp"
    """Policy name (checkpoint versions start with it; announcements are keyed by it)."""
    obs_keys: tuple[str, ...] = (
        "object",
        "robot0_eef_pos",
        "robot0_eef_quat",
        "robot0_gripper_qpos",
    )
    """Low-dim observation keys, concatenated in this order."""
    cameras: tuple[str, ...] = ()
    """Camera names; each reads the observation key ``<camera>_image`` (H,W,3) uint8."""
    crop_hw: tuple[int, int] = (76, 76)
    """Crop size: random crop in training, centre crop in evaluation."""
    image_feature_dim: int = 64
    """Feature size per camera (Linear after the spatial softmax)."""
    num_keypoints: int = 32
    """Spatial-softmax keypoints per camera."""
    n_obs_steps: int = 2
    """To: observation steps the policy conditions on."""
    horizon: int = 16
    """T: actions predicted per sample (divisible by 2**(len(down_dims)-1))."""
    n_action_steps: int = 8
    """Ta: actions executed per prediction."""
    down_dims: tuple[int, ...] = (256, 512, 1024)
    """U-Net channel widths per level."""
    diffusion_step_embed_dim: int = 256
    """Size of the diffusion-step embedding."""
    kernel_size: int = 5
    """Temporal convolution kernel size."""
    n_groups: int = 8
    """GroupNorm groups in the U-Net."""
    cond_predict_scale: bool = True
    """FiLM predicts scale and bias (True, the reference's setting) or bias only."""
    num_train_timesteps: int = 100
    """K: diffusion steps in training."""
    beta_schedule: Literal["squaredcos_cap_v2", "linear"] = "squaredcos_cap_v2"
    """Noise schedule."""
    clip_sample: bool = True
    """Clip the predicted clean sample to [-1, 1] at every reverse step."""
    sampler: Literal["ddpm", "ddim"] = "ddpm"
    """Reverse process at inference (DDPM: the paper's sim numbers; DDIM: fast path)."""
    num_inference_steps: int = 100
    """Reverse steps at inference (divides K; DDIM typically 8-16)."""
    normalization: Mapping[str, Literal["limits", "max_abs", "identity"]] = field(
        default_factory=dict
    )
    """Per key (an obs key or ``action``): limits (the default: per-dimension min-max to
    [-1, 1]), max_abs (one scale shared by all such keys: the reference's low-dim obs rule) or
    identity (quaternions; delta actions already in [-1, 1]). See normalizer.py."""
    action_rotation: Literal["axis_angle", "rotation_6d"] = "axis_angle"
    """How action dims 3:6 (the rotation) are modelled: as the cell's axis-angle, or as 6-D
    (the reference's choice for absolute pose targets; policies.action_repr)."""

    def __post_init__(self) -> None:
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError("horizon must be divisible by 2**(len(down_dims)-1)")
        if self.n_obs_steps + self.n_action_steps - 1 > self.horizon:
            raise ValueError("n_obs_steps + n_action_steps - 1 must not exceed the horizon")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must lie in [1, num_train_timesteps]")
        self.check_normalization()


class DiffusionPolicy(nn.Module):
    """Obs encoder + noise-predicting U-Net + normaliser; built from a config and a spec."""

    ALGORITHM = ALGORITHM

    def __init__(self, config: DiffusionConfig, spec: PolicySpec):
        super().__init__()
        missing = [k for k in config.input_keys if k not in spec.obs]
        if missing:
            raise KeyError(f"the spec has no observation key {missing[0]!r}")
        self.config, self.spec = config, spec
        self.obs_encoder = ObsEncoder(
            {k: spec.obs[k].shape for k in config.obs_keys},
            config.image_keys,
            config.crop_hw,
            config.num_keypoints,
            config.image_feature_dim,
        )
        self.action_repr = ActionRepr(config.action_rotation, spec.action_dim)
        self.model = ConditionalUnet1D(
            self.action_repr.dim,
            self.obs_encoder.output_dim * config.n_obs_steps,
            config.diffusion_step_embed_dim,
            config.down_dims,
            config.kernel_size,
            config.n_groups,
            config.cond_predict_scale,
        )
        self.normalizer = LinearNormalizer()
        self.scheduler = NoiseScheduler(
            config.num_train_timesteps, config.beta_schedule, config.clip_sample
        )

    @property
    def normalized_keys(self) -> list[str]:
        """Keys whose statistics the normaliser must hold: low-dim obs keys and ``action``."""
        return [*self.config.obs_keys, "action"]

    def _global_cond(
        self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None
    ) -> torch.Tensor:
        """{key: (B,To',...)} -> (B, To*Do): the first To steps, normalised and encoded."""
        to = self.config.n_obs_steps
        flat = {}
        for key in self.config.input_keys:
            x = obs[key][:, :to]
            if x.shape[1] != to:
                raise ValueError(f"obs {key!r} has {x.shape[1]} steps, the policy needs To={to}")
            if key in self.config.obs_keys:
                x = self.normalizer.normalize(key, x.float())
            flat[key] = x.reshape(-1, *x.shape[2:])
        b = next(iter(obs.values())).shape[0]
        return self.obs_encoder(flat, generator).reshape(b, -1)

    def compute_loss(
        self,
        batch: Mapping[str, object],
        generator: torch.Generator | None = None,
        rows: tuple[int, int, int] | None = None,
    ) -> torch.Tensor:
        """{"obs": {key: (B,>=To,...)}, "action": (B,T,Da)} -> scalar epsilon-MSE loss.

        ``rows`` (lo, hi, n): the batch is rows lo..hi of a global batch of n (data-parallel
        training, learner.distributed): the noise and timesteps are drawn for all n rows and
        sliced, so each process uses exactly the draws one process would have for its rows.
        (Random crops of image keys are drawn per process: the same distribution, not the
        same draws.)"""
        cond = self._global_cond(batch["obs"], generator)  # type: ignore[arg-type]
        action = self.normalizer.normalize(
            "action", self.action_repr.encode(batch["action"].float())
        )  # type: ignore[union-attr]
        dev = action.device
        lo, hi, n = rows if rows is not None else (0, action.shape[0], action.shape[0])
        if hi - lo != action.shape[0]:
            raise ValueError(f"rows {lo}..{hi} of {n} for a batch of {action.shape[0]}")
        noise = torch.randn((n, *action.shape[1:]), generator=generator)[lo:hi].to(dev)
        t = torch.randint(0, self.scheduler.num_train_timesteps, (n,), generator=generator)[
            lo:hi
        ].to(dev)
        noisy = self.scheduler.add_noise(action, noise, t)
        return F.mse_loss(self.model(noisy, t, cond).float(), noise)

    @torch.no_grad()
    def predict_action(
        self,
        obs: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """{key: (B,To,...)} -> (B,Ta,Da) unnormalised actions To-1 .. To+Ta-2 of the T sampled."""
        cfg = self.config
        method = sampler or cfg.sampler
        n = num_inference_steps or cfg.num_inference_steps
        cond = self._global_cond(obs, generator)
        b, dev = cond.shape[0], cond.device
        x = torch.randn((b, cfg.horizon, self.action_repr.dim), generator=generator).to(dev)
        for t in self.scheduler.timesteps(n):
            tt = torch.full((b,), t, dtype=torch.long, device=dev)
            eps = self.model(x, tt, cond).to(x.dtype)
            x = self.scheduler.step(eps, t, x, n, method, generator)
        actions = self.action_repr.decode(self.normalizer.unnormalize("action", x))
        start = cfg.n_obs_steps - 1
        return actions[:, start : start + cfg.n_action_steps]


def n_denoiser_parameters(policy: DiffusionPolicy) -> int:
    """Scalar parameters of the denoising network (the U-Net)."""
    return sum(p.numel() for p in policy.model.parameters())
