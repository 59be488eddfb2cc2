"""ACT as an autoil policy: ``[policy] algorithm = "act"`` (the network: :mod:`policies.act.model`).

The same interface as :class:`policies.diffusion.DiffusionPolicy`, so the learner, checkpoints,
actors and ``autoil eval`` treat both alike:

* ``compute_loss(batch)``: {"obs": {key: (B,1,...)}, "action": (B,k,Da)} -> L1 + kl_weight x KL
  (actions normalised per ``normalization``, as Diffusion Policy's);
* ``predict_action(obs)``: {key: (B,1,...)} -> (B,Ta,Da): the first Ta of the k predicted
  (the latent at the prior's mean; deterministic, so the sampling seed changes nothing).

Observations: ``obs_keys`` concatenated into one low-dim state token, each of ``cameras`` through
its own ResNet-18 (images cropped like Diffusion Policy's: random in training, centred in
evaluation). One observation step (ACT conditions on the current one). Training windows are
Diffusion Policy's (``learner.dataset``): a chunk running past the episode's end repeats the last
action rather than being masked as the reference masks it. Temporal ensembling is not implemented
(the study executed 8 of 16 actions per decision, which this does).
"""

from __future__ import annotations

from collections.abc import Mapping
import math
from dataclasses import dataclass, field, fields
from typing import Literal

import torch
from torch import nn

from bus.messages import PolicySpec
from policies.act.model import ACTModel, ACTModelConfig, act_loss
from policies.algorithms import ObservedKeys
from policies.diffusion.normalizer import LinearNormalizer
from policies.diffusion.obs_encoder import image_to_float
from policies.diffusion.vision import crop

ALGORITHM = "act"


@dataclass(frozen=True)
class ACTConfig(ObservedKeys):
    """The ``[policy]`` table of ``algorithm = "act"``."""

    name: str = "act"
    """Policy name (checkpoint versions start with it)."""
    obs_keys: tuple[str, ...] = ("object", "robot0_eef_pos", "robot0_eef_quat",
                                 "robot0_gripper_qpos")  # fmt: skip
    """Low-dim observation keys, concatenated in this order into the state token."""
    cameras: tuple[str, ...] = ()
    """Camera names; each reads ``<camera>_image`` (H,W,3) uint8."""
    crop_hw: tuple[int, int] = (76, 76)
    """Crop size of every camera image."""
    horizon: int = 16
    """k: the action chunk predicted per decision (the study's 16; the reference's 100)."""
    n_action_steps: int = 8
    """Actions executed per decision (the study's 8)."""
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 7
    """Every one is used (the reference reads only its first: policies.act.model)."""
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0
    """beta: weight of the KL term (the reference's 10)."""
    normalization: Mapping[str, Literal["limits", "max_abs", "identity"]] = field(default_factory=dict)
    """Per key, as for Diffusion Policy (policies.diffusion.normalizer); default limits."""

    n_obs_steps = 1
    """ACT conditions on the current observation only (not a config key)."""

    def __post_init__(self) -> None:
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError("n_action_steps must lie in [1, horizon]")
        if self.kl_weight < 0:
            raise ValueError("kl_weight must be >= 0")
        self.check_normalization()
        self.model_config()  # its own checks (heads divide dim_model ...)

    def model_config(self) -> ACTModelConfig:
        """The network's sizes: the fields both configs have, and the chunk (``horizon``)."""
        sizes = {f.name: getattr(self, f.name) for f in fields(ACTModelConfig)
                 if hasattr(self, f.name)}  # fmt: skip
        return ACTModelConfig(**sizes, chunk_size=self.horizon)


class ACTPolicy(nn.Module):
    """Normaliser + the ACT network; built from a config and a spec."""

    ALGORITHM = ALGORITHM

    def __init__(self, config: ACTConfig, spec: PolicySpec):
        super().__init__()
        missing = [k for k in config.input_keys if k not in spec.obs]
        if missing:
            raise KeyError(f"the spec has no observation key {missing[0]!r}")
        self.config, self.spec = config, spec
        state_dim = sum(math.prod(spec.obs[k].shape) for k in config.obs_keys)
        self.model = ACTModel(config.model_config(), state_dim, spec.action_dim,
                              config.image_keys)  # fmt: skip
        self.normalizer = LinearNormalizer()

    @property
    def normalized_keys(self) -> list[str]:
        return [*self.config.obs_keys, "action"]

    def _inputs(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None,
                ) -> tuple[torch.Tensor | None, dict[str, torch.Tensor]]:  # fmt: skip
        parts = [self.normalizer.normalize(k, obs[k][:, -1].float()).flatten(1)
                 for k in self.config.obs_keys]  # fmt: skip
        state = torch.cat(parts, dim=1) if parts else None
        images = {k: crop(image_to_float(obs[k][:, -1]), self.config.crop_hw, generator,
                          random=self.training) for k in self.config.image_keys}  # fmt: skip
        return state, images

    def compute_loss(self, batch: Mapping[str, object],
                     generator: torch.Generator | None = None) -> torch.Tensor:  # fmt: skip
        """{"obs": {key: (B,>=1,...)}, "action": (B,k,Da)} -> L1 + kl_weight x KL."""
        state, images = self._inputs(batch["obs"], generator)  # type: ignore[arg-type]
        actions = self.normalizer.normalize("action", batch["action"].float())  # type: ignore[union-attr]
        pred, dist = self.model(state, images, actions)
        return act_loss(pred, actions, None, dist, self.config.kl_weight)[0]

    @torch.no_grad()
    def predict_action(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None,
                       sampler: str | None = None, num_inference_steps: int | None = None) -> torch.Tensor:  # fmt: skip
        """{key: (B,>=1,...)} -> (B,Ta,Da) unnormalised: the first Ta of the chunk (latent 0)."""
        if sampler is not None or num_inference_steps is not None:
            raise ValueError("ACT has no sampler or inference steps to set (diffusion only)")
        state, images = self._inputs(obs, generator)
        pred, _ = self.model(state, images)
        return self.normalizer.unnormalize("action", pred)[:, : self.config.n_action_steps]
