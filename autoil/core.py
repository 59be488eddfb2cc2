"""The vocabulary of autoil: small interfaces that every service is assembled from.

Each protocol states its contract in one line; services receive implementations through their
constructors (``make_*`` functions), so the same parts run in one process or across many machines.

Shapes use Diffusion Policy's notation: To = n_obs_steps, Ta = n_action_steps, T = horizon,
Da = action dimension, Do = observation feature dimension.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

Observation = Mapping[str, np.ndarray]
"""One observation: key -> array (images H,W,3 uint8 upright; low-dim float vectors)."""


@runtime_checkable
class Cell(Protocol):
    """A robot cell, simulated or real: observations in, timestamped actions out."""

    def get_obs(self) -> Observation:
        """The latest observation; never blocks longer than one control period."""

    def exec_actions(self, actions: np.ndarray, timestamps_ns: np.ndarray) -> None:
        """Schedule actions (Ta,Da) for monotonic times (Ta,) in ns; a simulator steps them now."""

    def close(self) -> None:
        """Release the simulator or the robot link."""


@runtime_checkable
class Policy(Protocol):
    """Maps an observation history to an action chunk."""

    def reset(self) -> None:
        """Forget the history of the previous episode."""

    def predict_action(self, obs_history: list[Observation]) -> np.ndarray:
        """To observations (oldest first) -> actions (T or Ta, Da) to execute from now on."""


@runtime_checkable
class PolicySource(Protocol):
    """Where an actor gets its current policy (hot-swapped between episodes)."""

    def latest(self) -> tuple[str, Policy] | None:
        """(version, policy) of the newest verified checkpoint, or None; never blocks."""


@runtime_checkable
class EpisodeSink(Protocol):
    """Where finished episodes go (a local directory, or the store over the bus with a spool)."""

    def submit(self, episode: Any) -> None:
        """Take an episode; raises if it cannot be kept (e.g. spool full). Never drops silently."""


@runtime_checkable
class ReplayStore(Protocol):
    """Durable episodes and their tags."""

    def list_episodes(self, **filters: Any) -> list[Mapping[str, Any]]:
        """Index rows of committed episodes matching the filters."""

    def read_episode(self, episode_id: str) -> Any:
        """One committed episode, whole; raises KeyError when unknown."""


@runtime_checkable
class SuccessDetector(Protocol):
    """Labels an episode as success or failure."""

    name: str
    version: str

    def detect(self, episode: Any) -> tuple[bool, float]:
        """(label, score in [0, 1]) for a committed episode."""


@runtime_checkable
class ResetPrimitive(Protocol):
    """One way of putting a cell back into an initial state, bounded in time."""

    name: str

    def run(self, cell: Cell, target: Any, timeout_s: float) -> bool:
        """Try to bring the cell to ``target``; True when it reports success."""


@runtime_checkable
class Service(Protocol):
    """A long-running process part: started, then stopped once."""

    def start(self) -> None:
        """Open its bus endpoints; returns once it is serving."""

    def stop(self) -> None:
        """Close endpoints and flush; idempotent."""
