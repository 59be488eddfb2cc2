"""The ``[reset]`` table: :class:`ResetConfig` (one frozen dataclass, a docstring per field)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from bus.keys import check_id

_PRIMITIVES = ("restore_state", "replay_trajectory", "pick_and_place", "retrieve")


@dataclass(frozen=True)
class ResetConfig:
    """The reset service of one fleet."""

    node_id: str = "reset-0"
    """Liveliness ``alive/reset/{node_id}``; prefix of plan and operator-request ids."""
    cells: tuple[str, ...] = ()
    """Cells to coordinate; empty: every cell whose actor reports a status (``--follow-resets``)
    while it holds its liveliness token ``alive/actor/CELL`` (on a secure fleet only the cell's
    own identity can), up to ``max_cells``."""
    max_cells: int = 256
    """Most cells coordinated when ``cells`` is empty: a status from one more is refused
    (logged), so nothing a sender makes up grows the service's state without bound."""
    task: str = "Lift"
    """Task of every cell not named in ``cell_tasks``."""
    cell_tasks: Mapping[str, str] = field(default_factory=dict)
    """Per-cell task, e.g. ``{ cell-3 = "NutAssemblySquare" }``."""
    on_success: str = "replay_trajectory"
    """Primitive after a success tag (e.g. replay the "remove from goal" trajectory)."""
    on_failure: str = "pick_and_place"
    """Primitive after a failure (or error, or no tag in time): randomise the placement."""
    first: str = "restore_state"
    """Primitive of a cell's first reset and after an aborted episode."""
    pick_retry: str = "retrieve"
    """Primitive of a retry after a failed ``pick_and_place`` (``retrieve`` first pulls back an
    object that left the workspace; ``pick_and_place`` repeats the same attempt)."""
    task_primitives: Mapping[str, str] = field(default_factory=dict)
    """Per-task overrides, keys ``TASK.success`` / ``TASK.failure`` / ``TASK.first``."""
    timeout_s: float = 20.0
    """Bound of one plan (the actor fails it past this); the service waits 5 s longer."""
    max_retries: int = 2
    """Failed plans retried (same target) before an ``OperatorRequest``."""
    tag_timeout_s: float = 120.0
    """Reset anyway (as after a failure) when an episode's tag is this late."""
    episode_timeout_s: float = 900.0
    """An episode that never ends in this long is treated as aborted and the cell reset."""
    seed: int = 0
    """Seeds the mixture draws; rho_0 seeds are ``seed0 + k``."""
    seed0: int = 1_000_000
    """First seed of the env distribution (unique per draw within one service run)."""
    explicit_fraction: float = 0.0
    """Probability of targeting an explicit state (when the task has any)."""
    explicit_episode_files: tuple[str, ...] = ()
    """MCAP episode files whose initial states are explicit states (``target_id = ep-ID``)."""
    explicit_episode_ids: tuple[str, ...] = ()
    """Stored episodes (fetched from the store over the bus at start) whose initial states are
    explicit states (``target_id = ep-ID``): e.g. the recipe's failure-guided collection, from
    the round's failed rollouts. A missing one is an error."""
    explicit_by_operator: bool = False
    """Explicit targets are set up by a person: instead of a plan, an ``OperatorRequest`` (kind
    ``set_scene``) names the target state and its first observation's object and end-effector
    positions (``autoil operator`` lists it); the resolution sends the ``operator`` check plan
    (in simulation it restores the state). For cells that cannot restore a state (a real cell),
    e.g. a failure-guided human collection (``recipe.guided_by_operator``)."""
    explicit_from_failures: bool = False
    """Add the initial state of every failed episode (fetched from the store) to its task's
    explicit states: resets revisit the states the policy failed from."""
    explicit_near_radius_m: float = 0.0
    """0: an explicit target is its stored state, restored exactly (its own seed too: a rollout
    of the same checkpoint from it replays the episode it came from). > 0: a draw *near* it: a
    fresh rho_0 seed (the robot's start and the sampling noise) with each object at its stored
    pose plus a uniform xy offset within this radius, metres (the recipe's near-failure
    collection, ``recipe.guided_radius_m``)."""
    variant_scale: float = 0.0
    """rho'_0: when > 0 (then > 1), ``variant_fraction`` of rho_0 draws move the object into the
    ring between its placement box and that box x this factor (``object_xy_scale``)."""
    variant_fraction: float = 0.0
    accounting_path: str = "reset_accounting.json"
    """JSON file of per-cell reset accounting, rewritten on every change (the recipe reads it)."""
    metrics_interval_s: float = 2.0
    """Period of the ``Metrics`` publication on ``metrics/reset/{node_id}``."""

    def __post_init__(self) -> None:
        check_id(self.node_id, "node_id")
        for cell in (*self.cells, *self.cell_tasks):
            check_id(cell, "cell")
        for name in ("on_success", "on_failure", "first", "pick_retry"):
            if getattr(self, name) not in _PRIMITIVES:
                raise ValueError(
                    f"{name} must be one of {_PRIMITIVES}, got {getattr(self, name)!r}"
                )
        for key, prim in self.task_primitives.items():
            task, _, when = key.partition(".")
            if not task or when not in ("success", "failure", "first") or prim not in _PRIMITIVES:
                raise ValueError(
                    f"task_primitives {key!r} = {prim!r}: keys TASK.success|failure|"
                    f"first, values one of {_PRIMITIVES}"
                )
        for episode_id in self.explicit_episode_ids:
            check_id(episode_id, "explicit_episode_ids")
        if isinstance(self.max_cells, bool) or not isinstance(self.max_cells, int):
            raise ValueError(f"max_cells must be an int, got {self.max_cells!r}")
        if not 1 <= self.max_cells <= 100_000:
            raise ValueError(f"max_cells must lie in [1, 100000], got {self.max_cells}")
        if not 0 <= self.explicit_near_radius_m <= 0.5:
            raise ValueError(
                f"explicit_near_radius_m must lie in [0, 0.5] m, got {self.explicit_near_radius_m}"
            )
        if self.variant_scale and not self.variant_scale > 1:
            raise ValueError(
                f"variant_scale must be 0 (none) or > 1 (the ring beyond rho_0's box), got "
                f"{self.variant_scale}"
            )
        if not 0 < self.timeout_s <= 3600 or self.max_retries < 0:
            raise ValueError("timeout_s must lie in (0, 3600] and max_retries be >= 0")

    def task_of(self, cell: str) -> str:
        return self.cell_tasks.get(cell, self.task)

    def primitive(self, task: str, when: str) -> str:
        """The primitive for ``when`` in ``success``/``failure``/``first`` of ``task``."""
        default = {"success": self.on_success, "failure": self.on_failure, "first": self.first}
        return self.task_primitives.get(f"{task}.{when}", default[when])
