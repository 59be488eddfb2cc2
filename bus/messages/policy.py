"""Policy specs, checkpoint announcements and train requests."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id
from bus.messages.store import check_sha256


@dataclass(frozen=True)
class TensorSpec:
    """Shape and dtype of one observation key (per step, without the time axis)."""

    TYPE: ClassVar[str] = "TensorSpec"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    shape: tuple[int, ...]
    dtype: str

    def __post_init__(self) -> None:
        if not all(isinstance(n, int) and n > 0 for n in self.shape) or len(self.shape) > 4:
            raise ValidationError(f"bad shape {self.shape}")


ACTION_SPACES = ("delta", "absolute")
"""A cell's action spaces (actors.sim.action_space): delta actions or absolute pose targets."""


def check_action_space(space: str) -> str:
    """``space`` if it is one of ACTION_SPACES; ValidationError (a ValueError) otherwise."""
    if space not in ACTION_SPACES:
        raise ValidationError(f"action space must be one of {ACTION_SPACES}, got {space!r}")
    return space


@dataclass(frozen=True)
class PolicySpec:
    """What a policy consumes and produces; checked against the cell before loading.

    To = n_obs_steps, T = horizon, Ta = n_action_steps, Da = action_dim.
    """

    TYPE: ClassVar[str] = "PolicySpec"
    SCHEMA: ClassVar[int] = 2  # 2: action_space
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    MAX_ITEMS: ClassVar[int] = 1024
    obs: Mapping[str, TensorSpec]
    action_dim: int
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    algorithm: str = "diffusion"
    action_space: str = "delta"
    """The action space of the episodes it was trained on, which a cell must share."""

    def __post_init__(self) -> None:
        check_action_space(self.action_space)
        for key in self.obs:
            check_id(key, "observation key")
        for name in ("action_dim", "n_obs_steps", "horizon", "n_action_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValidationError(f"{name} must be a positive int")
        if self.n_obs_steps + self.n_action_steps - 1 > self.horizon:
            raise ValidationError("To + Ta - 1 must not exceed the horizon T")
        check_id(self.algorithm, "algorithm")


@dataclass(frozen=True)
class CheckpointAnnouncement:
    """Published on ``Keys.checkpoint(policy)``: a new checkpoint blob is in the store."""

    TYPE: ClassVar[str] = "CheckpointAnnouncement"
    SCHEMA: ClassVar[int] = 2  # 2: its spec's action_space
    # MAX_BYTES: spec and the version's parents
    MAX_BYTES: ClassVar[int] = 256 * 2**10
    MAX_ITEMS: ClassVar[int] = 4096
    policy: str
    version: str
    sha256: str
    size_bytes: int
    spec: PolicySpec
    step: int = 0
    round: int = 0
    parents: tuple[str, ...] = ()
    t_unix_ns: int = 0
    signature: bytes = b""
    """Learner's signature over the announcement without this field (empty: unsigned)."""

    def __post_init__(self) -> None:
        check_id(self.policy, "policy")
        check_id(self.version, "version")
        check_sha256(self.sha256)
        checks.non_negative_int(self.size_bytes, "size_bytes")
        checks.ids(self.parents, "parent version")


@dataclass(frozen=True)
class TrainRequest:
    """Ask the learner to train one policy (query to ``Keys.train_request()``)."""

    TYPE: ClassVar[str] = "TrainRequest"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 1 * 2**20
    MAX_ITEMS: ClassVar[int] = 4096
    request_id: str
    policy: str
    round: int
    mode: Literal["scratch", "finetune", "pretrain_finetune"] = "scratch"
    steps: int | None = None
    params: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_id(self.request_id, "request_id")
        check_id(self.policy, "policy")
        checks.one_of(self.mode, ("scratch", "finetune", "pretrain_finetune"), "mode")
        checks.str_map(self.params, "params")


@dataclass(frozen=True)
class TrainResult:
    TYPE: ClassVar[str] = "TrainResult"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 1 * 2**20
    MAX_ITEMS: ClassVar[int] = 4096
    request_id: str
    ok: bool
    version: str = ""
    reason: str = ""
    metrics: Mapping[str, float] = field(default_factory=dict)
