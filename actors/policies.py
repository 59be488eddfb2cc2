"""Policies an actor can run: scripted demonstrators (with privileged state), teleop, learned.

Each implements ``autoil.core.Policy``: ``reset()`` and ``predict_action(obs_history) -> (k, Da)``
actions to execute from now on (k = 1 for per-step policies, T for action-chunking ones; the
actor executes at most ``n_action_steps`` of them before asking again). ``done`` tells the actor
the policy considers the task complete (scripted demonstrators); learned policies never are.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from actors.demonstrators import DemoConfig, make_demonstrator

Observation = Mapping[str, np.ndarray]


class ScriptedPolicy:
    """A scripted demonstrator as a policy; reads the cell's privileged (true) state."""

    version = "scripted"

    def __init__(
        self,
        task: str,
        config: DemoConfig,
        privileged: Callable[[], dict],
        to_cell: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        """``to_cell``: the cell's conversion of the demonstrator's delta action (the cell's
        ``from_delta``, for a cell of another action space); None: execute it as it is."""
        self.demonstrator = make_demonstrator(task, config)
        self._privileged = privileged
        self._to_cell = to_cell
        self._rng = np.random.default_rng(config.seed)

    def reseed(self, seed: int) -> None:
        """Use ``seed`` for the next episode's operator style (reproducible demos)."""
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self.demonstrator.reset(self._rng)

    def predict_action(self, obs_history: list[Observation]) -> np.ndarray:
        action = np.asarray(
            self.demonstrator.act(self._privileged(), obs_history[-1]), dtype=np.float64
        )
        if self._to_cell is not None:  # converted now: from the state it will be executed in
            action = self._to_cell(action)
        return action[None]

    @property
    def done(self) -> bool:
        return bool(self.demonstrator.done)

    @property
    def operator_seconds(self) -> float:
        """Simulated operator time of the current episode (effort accounting)."""
        return float(self.demonstrator.operator_seconds)
