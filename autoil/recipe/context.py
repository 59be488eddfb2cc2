"""What a stage may use of the run: :class:`StageContext`, the narrow view of the conductor that
the stages (:mod:`autoil.recipe.stages`) and strategies (:mod:`autoil.recipe.strategies`) take.

The :class:`~autoil.recipe.conductor.Conductor` satisfies it; the stages never import the
conductor, so the conductor -> stages arrow is the only one between them (no import circle).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from autoil.recipe.config import RecipeConfig, RunState
from autoil.recipe.procs import Procs


class StageContext(Protocol):
    """The run as a stage sees it: its config and state, the bus and the store's rows, the
    cells it may start, the learners it may ask."""

    recipe: RecipeConfig
    """The ``[recipe]`` table."""
    state: RunState
    """Run id and the records of finished stages (``state.stages[name]``)."""
    data: dict[str, Any]
    """The whole config file's tables."""
    bus: Any
    """The conductor's bus session (``bus.session.Bus``)."""
    procs: Procs
    """The run's child processes and their logs."""
    services: list[str]
    """Names in ``procs`` of the services a stage's wait checks are alive."""
    eval_horizon: int
    """Steps of every evaluation trial."""
    human_file: str
    """The robomimic file of ``recipe.human = "robomimic"`` (absolute), else empty."""
    train_progress: dict[str, float]
    """The newest learner ``train`` telemetry (step, loss, samples/s; ``_at``: when)."""

    def rows(
        self, collection: str | None = "", *, duplicates: bool = False, **query: Any
    ) -> list[Any]:
        """The run's index rows matching ``query`` (``EpisodeQuery`` fields); a trial committed
        twice once unless ``duplicates``."""
        ...

    def experiment_of(self, rnd: int) -> Any:
        """The experiment (policy, train, data) that trains round ``rnd``'s policy."""
        ...

    def policy_of(self, rnd: int) -> str:
        """The name of round ``rnd``'s policy."""
        ...

    def split(self, n: int) -> list[int]:
        """``n`` episodes split over the run's cells."""
        ...

    def bus_flags(self, role: str = "operator", cell: str = "") -> list[str]:
        """Bus flags of a child process of ``role``."""
        ...

    def run_cells(
        self,
        stage: str,
        rnd: int,
        policy: str,
        counts: list[int],
        progress: Callable[[], str],
        *,
        source: str,
        seeds: list[int],
        version: str = "",
        version_round: int = -1,
        resets: bool = False,
        horizon: int = 0,
        success_rule: str = "",
        batch: int = 0,
        variant: str = "",
        collection: str = "",
        explicit_ids: tuple[str, ...] = (),
        by_operator: bool = False,
    ) -> None:
        """Run the cells for ``counts`` episodes and wait for all (Conductor.run_cells)."""
        ...

    def wait_committed(
        self, count: Callable[[], int], want: int, what: str, timeout_s: float = 60.0
    ) -> None:
        """Wait until ``count() >= want``."""
        ...
