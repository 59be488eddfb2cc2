"""IDQL (Implicit Diffusion Q-Learning, Hansen-Estruch et al. 2023): ``algorithm = "idql"``.

The actor IS a Diffusion Policy (:class:`policies.diffusion.DiffusionPolicy`: the same U-Net,
normaliser, DDPM/DDIM, loss), trained by behaviour cloning on every window the ``[data]``
selection gives it, successes and failures alike (``autonomous_filter = "all"`` is the point:
the critic, not the filter, separates them). Beside it an IQL critic
(:mod:`policies.idql.critic`) learns from the same windows which executed chunks lead to
success; the chunk of Ta actions is the critic's action (a Ta-step transition per decision).

* Critic inputs: the normalised low-dim observations of the To steps, flattened (B, To*Do), and
  the normalised executed chunk, actions To-1 .. To+Ta-2 of the window (exactly the Ta that
  ``predict_action`` executes), flattened (B, Ta*Da). Cameras are refused (ValueError at config
  time): the critic has no image features.
* Rewards, terminals, truncation (:mod:`learner.transitions`): sparse, 1 at the success step
  (the first recorded reward >= 1, else the last step of an ``env_success`` episode), which ends
  the episode for the critic; a transition from step t that reaches it at t + k has reward
  gamma^k and done = 1, the others bootstrap gamma^Ta V(s'). A failed episode's time-out is a
  truncation, never terminal: its last transitions bootstrap from V at its last window,
  discounted by the steps to the time-out.
* ``compute_loss(batch)`` = the actor's epsilon-MSE + ``critic_weight`` * (V expectile loss + Q
  TD loss); the batch needs the transition arrays (``NEEDS_TRANSITIONS``: the learner adds
  ``WindowDataset.transition_batch``). ``after_step()``, which the learner calls after every
  optimizer step, moves the target Q networks by Polyak averaging at rate ``target_update``;
  they require no gradients, so AdamW never sees them and the EMA copies them.
* ``predict_action(obs)``: {key: (B,To,...)} -> (B,Ta,Da): each observation repeated K =
  ``num_samples`` times, K chunks sampled by the actor (with the caller's generator, so a seed
  fixes the decision), each scored by min(Q1, Q2) (:meth:`IDQLPolicy.score`; the same argmax
  as Q - V), one picked. ``expectile`` (the default, IDQL's own extraction): a draw from the
  proposals with importance weights w = |tau - 1(Q < V)| / max(|Q - V|, resample_eps), the
  implicit policy of the expectile critic (Hansen-Estruch et al. 2023: the behaviour
  policy's samples resampled under the critic); ``greedy`` the argmax of min(Q1, Q2) (which
  exploits critic error: a named option, not IDQL); ``softmax`` a draw from softmax(Q /
  temperature). Draws use the caller's generator. A checkpoint's online critic is the EMA
  average of training's, which plays the part the reference gives its target critic at
  sampling. One decision costs K actor samples in one batch (bench/policy_latency.py
  --config configs/lift_idql.toml --baseline).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, cast

import torch

from bus.messages import PolicySpec
from policies.diffusion.policy import DiffusionConfig, DiffusionPolicy
from policies.idql.critic import IQLCritic, iql_losses

ALGORITHM = "idql"
SELECTIONS = ("expectile", "greedy", "softmax")
TRANSITION_KEYS = ("reward_step", "bootstrap_steps", "done", "valid", "next_obs")


@dataclass(frozen=True)
class IDQLConfig(DiffusionConfig):
    """The ``[policy]`` table of ``algorithm = "idql"``: every DiffusionConfig field (the actor)
    and the critic's."""

    name: str = "idql"
    """Policy name (checkpoint versions start with it)."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each Q and the V MLP."""
    expectile: float = 0.7
    """tau of V's expectile regression, in (0, 1) (0.5: V is the mean of Q)."""
    discount: float = 0.99
    """gamma per environment step, in (0, 1]; a chunk of Ta steps bootstraps with gamma^Ta."""
    target_update: float = 0.005
    """Polyak rate of the target Q networks per optimizer step, in (0, 1]."""
    critic_weight: float = 1.0
    """Weight of the critic's losses (V + Q) beside the actor's in compute_loss."""
    num_samples: int = 16
    """K: action chunks proposed by the actor per decision."""
    selection: Literal["expectile", "greedy", "softmax"] = "expectile"
    """expectile: IDQL's resampling, a proposal drawn with weight |tau - 1(Q < V)| / |Q - V|;
    greedy: the proposal with the highest min(Q1, Q2); softmax: drawn by softmax(Q / T)."""
    temperature: float = 1.0
    """T of the softmax selection (> 0)."""
    resample_eps: float = 1e-3
    """The expectile weights' floor on |Q - V| (> 0): a proposal scored exactly V would get an
    infinite weight."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cameras:
            raise ValueError(
                "idql: the critic reads low-dim observations only; cameras "
                f"{list(self.cameras)} are not supported"
            )
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must lie in (0, 1), got {self.expectile}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must lie in (0, 1], got {self.discount}")
        if not 0.0 < self.target_update <= 1.0:
            raise ValueError(f"target_update must lie in (0, 1], got {self.target_update}")
        if self.critic_weight < 0:
            raise ValueError(f"critic_weight must be >= 0, got {self.critic_weight}")
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if not self.resample_eps > 0:
            raise ValueError(f"resample_eps must be > 0, got {self.resample_eps}")
        if not self.critic_hidden or min(self.critic_hidden) < 1:
            raise ValueError(f"critic_hidden must be positive widths, got {self.critic_hidden}")


class IDQLPolicy(DiffusionPolicy):
    """The Diffusion Policy actor + an IQL critic; built from a config and a spec."""

    ALGORITHM = ALGORITHM
    NEEDS_TRANSITIONS = True
    """The learner adds WindowDataset.transition_batch to every batch."""
    INFERENCE_KEYS = ("num_samples", "selection", "temperature", "resample_eps")
    """Config fields ``autoil eval --set`` may change on a loaded checkpoint
    (:func:`policies.algorithms.set_inference`): num_samples = 1 is the actor alone."""

    def __init__(self, config: IDQLConfig, spec: PolicySpec):
        super().__init__(config, spec)
        obs_dim = config.n_obs_steps * sum(math.prod(spec.obs[k].shape) for k in config.obs_keys)
        self.critic = IQLCritic(
            obs_dim, config.n_action_steps * self.action_repr.dim, config.critic_hidden
        )
        self.last_terms: dict[str, torch.Tensor] = {}
        """The loss terms of the last ``compute_loss`` (actor, v, q), detached."""

    def critic_obs(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """{key: (B,>=To,...)} -> (B, To*Do): the first To steps, normalised, flattened."""
        to = self.config.n_obs_steps
        parts = []
        for key in self.config.obs_keys:
            x = obs[key][:, :to]
            if x.shape[1] != to:
                raise ValueError(f"obs {key!r} has {x.shape[1]} steps, the critic needs To={to}")
            parts.append(self.normalizer.normalize(key, x.float()).flatten(1))
        return torch.cat(parts, dim=1)

    def critic_action(self, chunk: torch.Tensor) -> torch.Tensor:
        """(B,Ta,Da) unnormalised executed chunk of cell actions -> (B, Ta*Da') normalised,
        flattened, in the actor's action representation (Da' dims: policies.action_repr)."""
        ta = self.config.n_action_steps
        if chunk.shape[1] != ta:
            raise ValueError(f"chunk has {chunk.shape[1]} actions, the critic scores Ta={ta}")
        return self.normalizer.normalize("action", self.action_repr.encode(chunk.float())).flatten(
            1
        )

    def executed(self, action: torch.Tensor) -> torch.Tensor:
        """(B,T,Da) window actions -> (B,Ta,Da): the ones predict_action would execute."""
        start = self.config.n_obs_steps - 1
        return action[:, start : start + self.config.n_action_steps]

    def critic_losses(self, batch: Mapping[str, object]) -> tuple[torch.Tensor, torch.Tensor]:
        """(v_loss, q_loss), scalars, of a window batch with its transition arrays."""
        missing = [k for k in TRANSITION_KEYS if k not in batch]
        if missing:
            raise KeyError(
                f"an IDQL batch needs the chunk transitions ({missing[0]!r} missing): "
                "add WindowDataset.transition_batch(ids) to it"
            )
        tb = cast(Mapping[str, Any], batch)
        gamma = torch.tensor(self.config.discount, dtype=torch.float64)
        k, n = tb["reward_step"], tb["bootstrap_steps"]
        reward = torch.where(k >= 0, gamma.to(k.device) ** k.clamp(min=0), 0.0).float()
        return iql_losses(
            self.critic,
            self.critic_obs(tb["obs"]),
            self.critic_action(self.executed(tb["action"])),
            reward,
            (gamma.to(n.device) ** n).float(),
            tb["done"].float(),
            self.critic_obs(tb["next_obs"]),
            tb["valid"].float(),
            self.config.expectile,
        )

    def loss_terms(
        self,
        batch: Mapping[str, object],
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """{"actor", "v", "q"} scalar losses of a window batch with its transition arrays."""
        v, q = self.critic_losses(batch)
        return {"actor": super().compute_loss(batch, generator), "v": v, "q": q}

    def compute_loss(
        self, batch: Mapping[str, object], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Windows + transitions -> actor loss + critic_weight * (v_loss + q_loss)."""
        t = self.loss_terms(batch, generator)
        self.last_terms = {k: v.detach() for k, v in t.items()}  # the learner logs them
        return t["actor"] + self.config.critic_weight * (t["v"] + t["q"])

    @torch.no_grad()
    def after_step(self) -> None:
        """Polyak-update the target Q networks (call after every optimizer step)."""
        self.critic.polyak(self.config.target_update)

    @torch.no_grad()
    def score(self, obs: Mapping[str, torch.Tensor], chunk: torch.Tensor) -> torch.Tensor:
        """{key: (B,To,...)}, (B,Ta,Da) unnormalised chunk -> (B,) min(Q1, Q2)."""
        return self.critic.q(self.critic_obs(obs), self.critic_action(chunk)).float()

    @torch.no_grad()
    def propose(
        self,
        obs: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """{key: (B,To,...)} -> (chunks (B,K,Ta,Da) unnormalised, scores (B,K))."""
        k = self.config.num_samples
        rep = {key: v.repeat_interleave(k, dim=0) for key, v in obs.items()}
        chunks = super().predict_action(rep, generator, sampler, num_inference_steps)
        b = chunks.shape[0] // k
        return chunks.reshape(b, k, *chunks.shape[1:]), self.score(rep, chunks).reshape(b, k)

    @torch.no_grad()
    def value(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """{key: (B,To,...)} -> (B,) V(s)."""
        return self.critic.value(self.critic_obs(obs)).float()

    def expectile_weights(self, scores: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """(B,K) min(Q1, Q2) of the proposals, (B,) V -> (B,K) IDQL's importance weights
        |tau - 1(Q < V)| / max(|Q - V|, resample_eps), unnormalised."""
        adv = scores.float() - values.float()[:, None]
        tau = self.config.expectile
        return torch.where(adv < 0, 1.0 - tau, tau) / adv.abs().clamp_min(self.config.resample_eps)

    def select(
        self,
        scores: torch.Tensor,
        generator: torch.Generator | None = None,
        values: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B,K) scores -> (B,) index of the chosen proposal (per ``config.selection``);
        ``values`` (B,) V(s) is what the expectile selection weighs against."""
        sel = self.config.selection
        if sel == "greedy":
            return scores.argmax(dim=1)
        if sel == "expectile":
            if values is None:
                raise ValueError("the expectile selection needs V(s): select(..., values=)")
            probs = self.expectile_weights(scores, values).cpu()
        else:
            probs = torch.softmax(scores.float().cpu() / self.config.temperature, dim=1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(1).to(scores.device)

    @torch.no_grad()
    def predict_action(
        self,
        obs: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """{key: (B,To,...)} -> (B,Ta,Da) unnormalised: the selected one of K proposals."""
        chunks, scores = self.propose(obs, generator, sampler, num_inference_steps)
        values = self.value(obs) if self.config.selection == "expectile" else None
        idx = self.select(scores, generator, values)
        return chunks[torch.arange(chunks.shape[0], device=chunks.device), idx]
