"""Success-service messages: stationarity alarms and the service's status (rates + alarms).

Rates are computed by ``success/stationarity.py``; a *scope* is either one cell (``scope =
"cell"``, ``scope_id`` = the cell id) or the whole fleet (``scope = "policy"``, ``scope_id =
"all"``), always per policy version.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id

Scope = Literal["cell", "policy"]
AlarmState = Literal["raised", "cleared"]


def _check_counts(successes: int, n: int, what: str) -> None:
    checks.non_negative_int(successes, f"{what}_successes")
    checks.non_negative_int(n, f"{what}_n")
    if successes > n:
        raise ValidationError(f"{what}_successes {successes} > {what}_n {n}")


@dataclass(frozen=True)
class StationarityAlarm:
    """The success rate of a scope dropped significantly versus its baseline window (or recovered).

    ``baseline``: the first ``window`` outcomes of this policy version in this scope; ``recent``:
    the last ``window`` outcomes after the baseline. ``z`` is the one-sided two-proportion z
    statistic (positive = recent is lower); ``rule`` spells the thresholds that fired.
    """

    TYPE: ClassVar[str] = "StationarityAlarm"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    scope: Scope
    scope_id: str
    policy_version: str
    detector: str
    state: AlarmState
    baseline_successes: int
    baseline_n: int
    recent_successes: int
    recent_n: int
    z: float
    rule: str = ""
    episode_id: str = ""
    """The episode whose tag changed the state ("" when unknown)."""
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        checks.one_of(self.scope, ("cell", "policy"), "scope")
        checks.one_of(self.state, ("raised", "cleared"), "state")
        for name in ("scope_id", "policy_version", "detector"):
            check_id(getattr(self, name), name)
        if self.episode_id:
            check_id(self.episode_id, "episode_id")
        _check_counts(self.baseline_successes, self.baseline_n, "baseline")
        _check_counts(self.recent_successes, self.recent_n, "recent")
        checks.finite_float(self.z, "z")

    @property
    def baseline_rate(self) -> float:
        return self.baseline_successes / self.baseline_n if self.baseline_n else 0.0

    @property
    def recent_rate(self) -> float:
        return self.recent_successes / self.recent_n if self.recent_n else 0.0


@dataclass(frozen=True)
class SuccessRate:
    """The rolling success rate of one scope and policy version over its last ``n`` outcomes."""

    TYPE: ClassVar[str] = "SuccessRate"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    scope: Scope
    scope_id: str
    policy_version: str
    successes: int
    n: int
    total: int
    """Outcomes seen in all (``n`` <= the window)."""

    def __post_init__(self) -> None:
        checks.one_of(self.scope, ("cell", "policy"), "scope")
        check_id(self.scope_id, "scope_id")
        check_id(self.policy_version, "policy_version")
        _check_counts(self.successes, self.n, "window")
        checks.non_negative_int(self.total, "total")

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else 0.0


@dataclass(frozen=True)
class SuccessStatus:
    """A success service's answer on ``Keys.success_status``: counters, rates, active alarms."""

    TYPE: ClassVar[str] = "SuccessStatus"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: rates of every cell and policy version
    MAX_BYTES: ClassVar[int] = 8 * 2**20
    MAX_ITEMS: ClassVar[int] = 2**17
    node_id: str
    tagged: int
    errors: int
    queue_depth: int
    overflows: int
    rates: tuple[SuccessRate, ...] = ()
    alarms: tuple[StationarityAlarm, ...] = ()
    """Alarms currently raised."""
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        check_id(self.node_id, "node_id")
        for name in ("tagged", "errors", "queue_depth", "overflows"):
            checks.non_negative_int(getattr(self, name), name)
