"""IQL's critic (Kostrikov et al. 2022) on (observation features, executed action chunk).

Two Q MLPs (clipped double Q), their target copies and one V MLP. Shapes: s (B,Ds) the
normalised low-dim observations of the To steps, flattened; a (B,Da*Ta) the normalised executed
chunk, flattened. Losses (:func:`iql_losses`):

* V: expectile regression, L_tau(min(Q1', Q2')(s, a) - V(s)), Q' the target networks;
* Q: (Q_i(s, a) - y)^2 summed over i = 1, 2, y = R + discount * (1 - done) * V(s'), no
  gradient through y.

The target networks are parameters with ``requires_grad = False`` (in the state dict, so a
resumed run keeps them; never in an optimizer, no weight decay, copied rather than averaged by
:class:`policies.diffusion.ema.EMA`); they move only by :meth:`IQLCritic.polyak`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int = 1) -> nn.Sequential:
    """Linear-ReLU layers of widths ``hidden``, then a Linear to ``out_dim``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """(B,) -> (B,): |tau - 1(diff < 0)| * diff^2 (tau = 0.5: half the squared error)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return weight * diff.square()


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` (B,) over the entries where ``mask`` (B,) is 1 (0 when there are none)."""
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


class IQLCritic(nn.Module):
    """Q1, Q2 (+ targets) on (s, a) and V on s; every output (B,)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + action_dim, hidden), mlp(obs_dim + action_dim, hidden)
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.v = mlp(obs_dim, hidden)

    def qs(
        self, s: torch.Tensor, a: torch.Tensor, target: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q1, Q2)(s, a), each (B,); ``target``: the target networks'."""
        x = torch.cat([s, a], dim=-1)
        q1, q2 = (self.q1_target, self.q2_target) if target else (self.q1, self.q2)
        return q1(x).squeeze(-1), q2(x).squeeze(-1)

    def q(self, s: torch.Tensor, a: torch.Tensor, target: bool = False) -> torch.Tensor:
        """min(Q1, Q2)(s, a): (B,)."""
        return torch.minimum(*self.qs(s, a, target))

    def value(self, s: torch.Tensor) -> torch.Tensor:
        """V(s): (B,)."""
        return self.v(s).squeeze(-1)

    @torch.no_grad()
    def polyak(self, rate: float) -> None:
        """target <- (1 - rate) * target + rate * online, for both Q networks."""
        for online, target in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
            for p, q in zip(online.parameters(), target.parameters()):
                q.lerp_(p.detach().to(q.dtype), rate)


def iql_losses(
    critic: IQLCritic,
    s: torch.Tensor,
    a: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    done: torch.Tensor,
    s_next: torch.Tensor,
    valid: torch.Tensor,
    expectile: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(v_loss, q_loss), scalars, averaged over the ``valid`` (B,) transitions.

    ``reward`` (B,) is the transition's discounted reward R, ``discount`` (B,) its bootstrap
    factor (gamma^Ta for a chunk), ``done`` (B,) 1 where it ends the episode.
    """
    with torch.no_grad():
        q_target = critic.q(s, a, target=True).float()
        y = reward + discount * (1.0 - done) * critic.value(s_next).float()
    v_loss = masked_mean(expectile_loss(q_target - critic.value(s).float(), expectile), valid)
    q1, q2 = critic.qs(s, a)
    q_loss = masked_mean((q1.float() - y).square() + (q2.float() - y).square(), valid)
    return v_loss, q_loss
