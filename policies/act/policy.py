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
action rather than being masked as the reference masks it.

Temporal ensembling (ACT's, optional: ``temporal_ensemble = true``, which needs
``n_action_steps = 1``): the policy predicts a chunk at every step and executes the weighted mean
of every chunk's action for the current step, weights exp(-m i) with i = 0 the oldest prediction
(ACT's convention: the oldest weighs most; m = ``temporal_ensemble_coeff``, the reference's 0.01).
The predictions of an episode are forgotten at ``reset_episode()`` (the actors' runtime calls it
at every episode start). The study executed 8 of the 16 actions per decision instead (the
default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Literal

import torch
from torch import nn

from bus.messages import PolicySpec
from policies.act.model import ACTModel, ACTModelConfig, act_loss
from policies.diffusion.normalizer import LinearNormalizer
from policies.diffusion.obs_encoder import image_to_float
from policies.diffusion.vision import crop
from policies.interface import ObservedKeys

ALGORITHM = "act"


@dataclass(frozen=True)
class ACTConfig(ObservedKeys):
    """The ``[policy]`` table of ``algorithm = "act"``."""

    name: str = "act"
    """Policy name (checkpoint versions start with it)."""
    obs_keys: tuple[str, ...] = (
        "object",
        "robot0_eef_pos",
        "robot0_eef_quat",
        "robot0_gripper_qpos",
    )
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
    normalization: Mapping[str, Literal["limits", "max_abs", "identity"]] = field(
        default_factory=dict
    )
    """Per key, as for Diffusion Policy (policies.diffusion.normalizer); default limits."""
    temporal_ensemble: bool = False
    """ACT's temporal ensembling: a chunk every step, the weighted mean executed (needs
    n_action_steps = 1)."""
    temporal_ensemble_coeff: float = 0.01
    """m of the weights exp(-m i), i = 0 the oldest prediction (>= 0; 0: a plain mean)."""

    n_obs_steps = 1
    """ACT conditions on the current observation only (not a config key)."""

    def __post_init__(self) -> None:
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError("n_action_steps must lie in [1, horizon]")
        if self.kl_weight < 0:
            raise ValueError("kl_weight must be >= 0")
        if self.temporal_ensemble and self.n_action_steps != 1:
            raise ValueError(
                "temporal_ensemble executes one action per prediction: set "
                f"n_action_steps = 1 (it is {self.n_action_steps})"
            )
        if self.temporal_ensemble_coeff < 0:
            raise ValueError("temporal_ensemble_coeff must be >= 0")
        self.check_normalization()
        self.model_config()  # its own checks (heads divide dim_model ...)

    def model_config(self) -> ACTModelConfig:
        """The network's sizes: the fields both configs have, and the chunk (``horizon``)."""
        sizes = {
            f.name: getattr(self, f.name) for f in fields(ACTModelConfig) if hasattr(self, f.name)
        }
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
        self.model = ACTModel(config.model_config(), state_dim, spec.action_dim, config.image_keys)
        self.normalizer = LinearNormalizer()
        self.ensembler = (
            TemporalEnsembler(config.temporal_ensemble_coeff, config.horizon)
            if (config.temporal_ensemble)
            else None
        )

    def reset_episode(self) -> None:
        """Forget the episode's predictions (temporal ensembling); a no-op without it."""
        if self.ensembler is not None:
            self.ensembler.reset()

    @property
    def normalized_keys(self) -> list[str]:
        return [*self.config.obs_keys, "action"]

    def _inputs(
        self,
        obs: Mapping[str, torch.Tensor],
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor | None, dict[str, torch.Tensor]]:
        parts = [
            self.normalizer.normalize(k, obs[k][:, -1].float()).flatten(1)
            for k in self.config.obs_keys
        ]
        state = torch.cat(parts, dim=1) if parts else None
        images = {
            k: crop(
                image_to_float(obs[k][:, -1]), self.config.crop_hw, generator, random=self.training
            )
            for k in self.config.image_keys
        }
        return state, images

    def compute_loss(
        self, batch: Mapping[str, object], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """{"obs": {key: (B,>=1,...)}, "action": (B,k,Da)} -> L1 + kl_weight x KL."""
        state, images = self._inputs(batch["obs"], generator)  # type: ignore[arg-type]
        actions = self.normalizer.normalize("action", batch["action"].float())  # type: ignore[union-attr]
        pred, dist = self.model(state, images, actions)
        return act_loss(pred, actions, None, dist, self.config.kl_weight)[0]

    @torch.no_grad()
    def predict_action(
        self,
        obs: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """{key: (B,>=1,...)} -> (B,Ta,Da) unnormalised: the first Ta of the chunk (latent 0)."""
        if sampler is not None or num_inference_steps is not None:
            raise ValueError("ACT has no sampler or inference steps to set (diffusion only)")
        state, images = self._inputs(obs, generator)
        pred, _ = self.model(state, images)
        actions = self.normalizer.unnormalize("action", pred)
        if self.ensembler is not None:
            return self.ensembler.update(actions)
        return actions[:, : self.config.n_action_steps]


class TemporalEnsembler:
    """ACT's temporal ensembling over the chunks of the last k calls (one call per step)."""

    def __init__(self, coeff: float, chunk: int):
        self.coeff, self.chunk = coeff, chunk
        self.preds: list[torch.Tensor] = []
        """The chunks (B,k,Da) of the last k calls, oldest first."""

    def reset(self) -> None:
        self.preds = []

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """(B,k,Da) this step's chunk -> (B,1,Da): every kept chunk's action for this step
        (chunk j of n, oldest first, was made n-1-j steps ago), weighted exp(-coeff j)."""
        if self.preds and self.preds[-1].shape[0] != chunk.shape[0]:
            self.reset()  # another batch: another set of episodes
        self.preds = [*self.preds, chunk][-self.chunk :]
        n = len(self.preds)
        acts = torch.stack([p[:, n - 1 - j] for j, p in enumerate(self.preds)], dim=1)
        w = torch.exp(-self.coeff * torch.arange(n, dtype=torch.float64)).to(acts.dtype)
        return (acts * (w / w.sum()).to(acts.device)[None, :, None]).sum(1, keepdim=True)
