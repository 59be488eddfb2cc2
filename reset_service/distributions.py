"""Initial-state distributions of one task: what a reset plan targets.

Every draw is a :class:`Target` that names the state (``target_id``) and, where the service knows
it exactly, carries it (``state``: a ``bus.messages.InitialState`` the actor restores bit-exactly).

* :class:`EnvDistribution` - rho_0, the env's own distribution: the plan names a seed
  (``params["seed"]``, ``target_id = "seed-N"``) and the actor draws with it; the state is
  reproducible from the seed alone, the service never holds it.
* :class:`ExplicitStates` - a list of exact states (``target_id = "ep-EPISODE"`` for the initial
  state of a recorded episode, e.g. a failed rollout; or any given id). Drawn in order, cycling.
* :class:`TaskDistribution` - the mixture the service uses per task: with probability
  ``explicit_fraction`` an explicit state (when there are any), else rho_0; an optional variant.
* Variant hook (rho'_0): a :class:`Variant` rewrites a seeded draw's params; implemented:
  :class:`ObjectXYScale`, which asks the actor to scale the object's table offset by ``scale``
  (``params["variant"] = "object_xy_scale"``), i.e. expanded placement ranges. The variant's state
  is still reproducible from (seed, scale); the actor verifies it against the expanded bounds.

Draws come from the distribution's own ``numpy`` generator (seeded), never a global one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from bus import messages as m
from bus.keys import check_id


@dataclass(frozen=True)
class Target:
    target_id: str
    state: m.InitialState | None = None
    params: Mapping[str, str] = field(default_factory=dict)


class Variant(Protocol):
    def apply(self, target: Target) -> Target:
        """A target of the variant distribution rho'_0 built from a rho_0 draw."""
        ...


@dataclass(frozen=True)
class ObjectXYScale:
    """rho'_0: the env's placement range expanded by ``scale`` (actor side: offset x scale)."""

    scale: float = 1.5

    def apply(self, target: Target) -> Target:
        if target.state is not None:
            return target  # exact states are not varied
        params = {**target.params, "variant": "object_xy_scale", "scale": f"{self.scale:g}"}
        return Target(f"{target.target_id}-x{self.scale:g}", None, params)


class EnvDistribution:
    """rho_0: seeds ``seed0, seed0 + 1, ...`` (one per draw, unique within this service)."""

    def __init__(self, seed0: int = 1_000_000):
        self._next = int(seed0)

    def draw(self) -> Target:
        seed, self._next = self._next, self._next + 1
        return Target(f"seed-{seed}", None, {"seed": str(seed)})


class ExplicitStates:
    """Exact states, drawn in insertion order and cycled; ``add`` is idempotent on the id."""

    def __init__(self, max_states: int = 1000):
        self._states: dict[str, m.InitialState] = {}
        self._order: list[str] = []
        self._i = 0
        self._refused: set[str] = set()
        self.max_states = max_states

    def __len__(self) -> int:
        return len(self._order)

    def add(self, target_id: str, state: m.InitialState) -> bool:
        """Add one state; False when the id is known or the list is full."""
        check_id(target_id, "target_id")
        if (
            target_id in self._states
            or target_id in self._refused
            or len(self._order) >= self.max_states
        ):
            return False
        self._states[target_id] = state
        self._order.append(target_id)
        return True

    def discard(self, target_id: str) -> bool:
        """Drop a state for good (a cell refused it: its model is not the cell's); an ``add``
        of the same id later is refused too. False when it was not there."""
        self._refused.add(target_id)
        if target_id not in self._states:
            return False
        del self._states[target_id]
        self._order.remove(target_id)
        return True

    def draw(self) -> Target:
        if not self._order:
            raise LookupError("no explicit initial states")
        tid = self._order[self._i % len(self._order)]
        self._i += 1
        return Target(tid, self._states[tid], {})


class TaskDistribution:
    """What the service draws for one task (see module docstring)."""

    def __init__(
        self,
        task: str,
        *,
        seed: int,
        seed0: int,
        explicit_fraction: float = 0.0,
        variant: Variant | None = None,
        variant_fraction: float = 0.0,
        near_radius: float = 0.0,
    ):
        if not 0.0 <= explicit_fraction <= 1.0 or not 0.0 <= variant_fraction <= 1.0:
            raise ValueError("explicit_fraction and variant_fraction must lie in [0, 1]")
        self.task = task
        self.env = EnvDistribution(seed0)
        self.explicit = ExplicitStates()
        self.explicit_fraction, self.variant, self.variant_fraction = (
            explicit_fraction,
            variant,
            variant_fraction,
        )
        self._rng = np.random.default_rng(seed)
        self.near_radius = float(near_radius)

    def draw(self) -> Target:
        """One target: explicit (with ``explicit_fraction``, when any), else rho_0 or rho'_0.
        With ``near_radius`` > 0 an explicit target is a draw *near* its state (a fresh seed
        of rho_0's sequence; objects within the radius of their stored poses), not the state
        itself: restoring it would replay the episode it came from."""
        if len(self.explicit) and self._rng.random() < self.explicit_fraction:
            t = self.explicit.draw()
            if self.near_radius <= 0:
                return t
            seed = self.env.draw().params["seed"]
            params = {"seed": seed, "near_radius": f"{self.near_radius:g}", "near_of": t.target_id}
            return Target(f"{t.target_id}-near-{seed}", t.state, params)
        target = self.env.draw()
        if self.variant is not None and self._rng.random() < self.variant_fraction:
            target = self.variant.apply(target)
        return target
