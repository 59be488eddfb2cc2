"""Actor-side adapter: a checkpoint behind ``autoil.core.Policy``.

``DiffusionRuntime.predict_action(obs_history)`` takes the last To observations (oldest first;
a shorter history is padded by repeating its first entry, as at an episode start), stacks each
key the policy reads into (1,To,...) tensors, samples one action chunk and returns (Ta,Da)
float32 numpy actions. Sampling noise comes from a generator seeded at construction and on every
``reset(seed)`` / ``reseed(seed)``; an actor's ``Collector`` reseeds it with every episode's seed
(as ``autoil eval`` does per trial), so a rollout is a function of (checkpoint, seed). Blocks for
one sampling pass (ms to ~1 s on a CPU).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from policies.checkpoint import CheckpointMeta, check_spec, load_bytes, load_checkpoint
from policies.diffusion.policy import DiffusionPolicy


class DiffusionRuntime:
    """A loaded Diffusion Policy for an actor; ``version`` names the checkpoint."""

    def __init__(
        self,
        policy: DiffusionPolicy,
        meta: CheckpointMeta,
        *,
        seed: int = 0,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
    ):
        self.policy = policy.eval()
        self.meta = meta
        self.version = meta.version
        self.spec = meta.spec
        self.sampler, self.num_inference_steps = sampler, num_inference_steps
        self._device = next(policy.parameters()).device
        self._seed = seed
        self._gen = torch.Generator().manual_seed(seed)

    @classmethod
    def from_path(cls, path: Path, **kwargs: object) -> DiffusionRuntime:
        """Load ``path`` (.safetensors with its .json sidecar; sha256 verified)."""
        device = kwargs.pop("device", "cpu")
        policy, meta = load_checkpoint(Path(path), device)  # type: ignore[arg-type]
        return cls(policy, meta, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def from_bytes(
        cls, blob: bytes, expected_sha256: str | None = None, **kwargs: object
    ) -> DiffusionRuntime:
        """Load .safetensors bytes (e.g. fetched from the store); sha256 verified when given."""
        device = kwargs.pop("device", "cpu")
        policy, meta = load_bytes(blob, expected_sha256, device)  # type: ignore[arg-type]
        return cls(policy, meta, **kwargs)  # type: ignore[arg-type]

    def check_cell(
        self,
        obs_spec: Mapping[str, tuple[tuple[int, ...], str]],
        action_dim: int,
        action_space: str = "delta",
    ) -> None:
        """Raise SpecMismatch unless this policy fits the cell."""
        check_spec(self.spec, obs_spec, action_dim, action_space)

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode (the runtime keeps no history; a policy that does, such as ACT's
        temporal ensembling, forgets its own: ``reset_episode``); reseed the sampler if given."""
        forget = getattr(self.policy, "reset_episode", None)
        if forget is not None:
            forget()
        if seed is not None:
            self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Seed the sampling noise of the next episode (``actors.collect.Collector`` calls this
        with the episode's seed before every episode)."""
        self._seed = int(seed)
        self._gen.manual_seed(self._seed)

    def predict_action(self, obs_history: list[Mapping[str, np.ndarray]]) -> np.ndarray:
        """To observations (oldest first) -> (Ta, Da) float32 actions to execute from now on."""
        to = self.spec.n_obs_steps
        if not obs_history:
            raise ValueError("predict_action needs at least one observation")
        hist = list(obs_history)[-to:]
        hist = [hist[0]] * (to - len(hist)) + hist
        obs = {}
        for key in self.spec.obs:
            arr = np.stack([np.asarray(o[key]) for o in hist])[None]
            obs[key] = torch.from_numpy(arr).to(self._device)
        actions = self.policy.predict_action(obs, self._gen, self.sampler, self.num_inference_steps)
        return actions[0].float().cpu().numpy().astype(np.float32)
