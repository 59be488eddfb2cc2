"""Fleet messages: success tags, resets, operators, telemetry, heartbeats, metrics."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id
from bus.messages.episode import InitialState

# Array fields keep a bare ``np.ndarray`` (hence ``type: ignore[type-arg]``): the codec reads
# these annotations at run time and matches ``tp is np.ndarray``; ``np.ndarray[...]`` is not.

Label = Literal["success", "failure", "error"]


@dataclass(frozen=True)
class Tag:
    """A detector's verdict on one episode (append-only; the newest of a detector wins)."""

    TYPE: ClassVar[str] = "Tag"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    episode_id: str
    label: Label
    score: float
    """Detector confidence that the episode succeeded, in [0, 1]."""
    detector: str
    detector_version: str = "1"
    latency_s: float = 0.0
    """From the commit event to the tag, seconds."""
    reason: str = ""
    t_unix_ns: int = 0
    cell: str = "unknown"
    policy_version: str = "none"

    def __post_init__(self) -> None:
        check_id(self.episode_id, "episode_id")
        checks.one_of(self.label, ("success", "failure", "error"), "label")
        checks.finite_float(self.score, "score", 0.0, 1.0)
        check_id(self.detector, "detector")
        checks.finite_float(self.latency_s, "latency_s", 0.0)
        check_id(self.cell, "cell")
        check_id(self.policy_version, "policy_version")


@dataclass(frozen=True)
class ResetPlan:
    """From the reset service to one cell: run ``primitive`` to reach ``target``.

    ``target`` is the exact initial state to restore (simulation) or None to let the cell draw
    from its own distribution; ``target_id`` names it in every case.
    """

    TYPE: ClassVar[str] = "ResetPlan"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: it carries an InitialState
    MAX_BYTES: ClassVar[int] = 8 * 2**20 + 1 * 2**20
    MAX_ITEMS: ClassVar[int] = 1024
    plan_id: str
    cell: str
    primitive: str
    target_id: str
    target: InitialState | None = None
    timeout_s: float = 30.0
    attempt: int = 0
    after_episode_id: str | None = None
    params: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("plan_id", "cell", "primitive", "target_id"):
            check_id(getattr(self, name), name)
        checks.finite_float(self.timeout_s, "timeout_s", 0.0, 3600.0)
        checks.non_negative_int(self.attempt, "attempt")
        if self.after_episode_id is not None:
            check_id(self.after_episode_id, "after_episode_id")
        checks.str_map(self.params, "params")


@dataclass(frozen=True)
class ResetResult:
    """From the cell back to the reset service after running a plan."""

    TYPE: ClassVar[str] = "ResetResult"
    SCHEMA: ClassVar[int] = 2  # 2: details
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    plan_id: str
    cell: str
    ok: bool
    verified: bool
    duration_s: float
    reason: str = ""
    t_unix_ns: int = 0
    details: Mapping[str, str] = field(default_factory=dict)
    """What the primitive did, e.g. ``skill``, ``steps``, ``place_error_m``, ``retrieved``."""

    def __post_init__(self) -> None:
        check_id(self.plan_id, "plan_id")
        check_id(self.cell, "cell")
        checks.finite_float(self.duration_s, "duration_s", 0.0)
        checks.str_map(self.details, "details", max_len=256)
        if len(self.details) > 32:
            raise ValidationError("details: at most 32 entries")


CellState = Literal[
    "ready", "running", "awaiting_tag", "resetting", "verifying", "operator", "down"
]


@dataclass(frozen=True)
class CellStatus:
    TYPE: ClassVar[str] = "CellStatus"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    cell: str
    state: CellState
    episode_id: str | None = None
    policy_version: str = "none"
    t_unix_ns: int = 0


@dataclass(frozen=True)
class OperatorRequest:
    """A person is needed at ``cell`` (e.g. a reset failed past its retries)."""

    TYPE: ClassVar[str] = "OperatorRequest"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    request_id: str
    cell: str
    kind: str
    reason: str
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        check_id(self.request_id, "request_id")
        check_id(self.cell, "cell")
        check_id(self.kind, "kind")


@dataclass(frozen=True)
class OperatorResolution:
    TYPE: ClassVar[str] = "OperatorResolution"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    request_id: str
    operator: str
    seconds: float
    """How long the person worked on it."""
    note: str = ""
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        check_id(self.request_id, "request_id")
        check_id(self.operator, "operator")
        checks.finite_float(self.seconds, "seconds", 0.0)


@dataclass(frozen=True)
class Telemetry:
    """Best-effort telemetry sample; may be dropped anywhere on the way."""

    TYPE: ClassVar[str] = "Telemetry"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: camera frames among its arrays
    MAX_BYTES: ClassVar[int] = 16 * 2**20
    MAX_ITEMS: ClassVar[int] = 4096
    source: str
    stream: str
    t_ns: int
    scalars: Mapping[str, float] = field(default_factory=dict)
    arrays: Mapping[str, np.ndarray] = field(default_factory=dict)  # type: ignore[type-arg]
    text: str = ""


@dataclass(frozen=True)
class Heartbeat:
    """Application heartbeat: sent from the process's main loop, so a hung loop stops it."""

    TYPE: ClassVar[str] = "Heartbeat"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 256 * 2**10
    role: str
    node_id: str
    seq: int
    interval_s: float
    unix_ns: int
    state: str = "ok"
    info: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_id(self.role, "role")
        check_id(self.node_id, "node_id")
        checks.non_negative_int(self.seq, "seq")
        checks.finite_float(self.interval_s, "interval_s", 0.001, 3600.0)
        checks.str_map(self.info, "info")


@dataclass(frozen=True)
class Metrics:
    TYPE: ClassVar[str] = "Metrics"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 1 * 2**20
    MAX_ITEMS: ClassVar[int] = 16_384
    role: str
    node_id: str
    step: int
    values: Mapping[str, float]
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        checks.float_map(self.values, "values")
