"""Episode messages: the chunks an actor streams to the store, and the store's acks.

Shapes: n = steps in a block, Da = action dimension, S = flat simulator state dimension.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id

# Array fields keep a bare ``np.ndarray`` (hence ``type: ignore[type-arg]``): the codec reads
# these annotations at run time and matches ``tp is np.ndarray``; ``np.ndarray[...]`` is not.

EPISODE_CHUNK_BYTES = 64 * 2**20
"""``EpisodeChunk.MAX_BYTES``: the largest message of the bus (the Zenoh configs' transport cap
is this plus room for Zenoh's own headers, ``bus.session.ZENOH_MAX_MESSAGE_BYTES``). The default
chunk (50 steps, two 84x84 cameras, states) is ~2.2 MB; the recorder cuts earlier where larger
cameras would pass :data:`CHUNK_BYTES`."""
CHUNK_BYTES = EPISODE_CHUNK_BYTES - 10 * 2**20
"""``StepBlock.MAX_BYTES``: the step block of one chunk, leaving 10 MiB of the chunk to the final
chunk's metadata (1 MiB) and initial state (8 MiB) and the envelope."""

Source = Literal["human", "autonomous", "evaluation"]
SOURCES: tuple[str, ...] = ("human", "autonomous", "evaluation")


@dataclass(frozen=True)
class InitialState:
    """Everything needed to put a simulated cell back into one exact initial state."""

    TYPE: ClassVar[str] = "InitialState"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: flat state (a few hundred float64) and the model XML (~1 MB for a scene)
    MAX_BYTES: ClassVar[int] = 8 * 2**20
    task: str
    flat_state: np.ndarray  # type: ignore[type-arg]
    """(S,) float64: the simulator's flat state (time, qpos, qvel, act...)."""
    model_xml: str = ""
    """The exact model (model-level randomisation such as Lift's cube size lives here)."""
    seed: int | None = None
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)  # type: ignore[type-arg]
    """Further exact state (e.g. MuJoCo warm-start accelerations), by name."""

    def __post_init__(self) -> None:
        check_id(self.task, "task")
        checks.array(self.flat_state, "flat_state", ndim=1, kinds="f", finite=True)
        for k, v in self.extra.items():
            checks.array(v, f"extra[{k!r}]", finite=True)


@dataclass(frozen=True)
class EpisodeMeta:
    """Per-episode metadata; also the ``episode`` metadata record of the MCAP file."""

    TYPE: ClassVar[str] = "EpisodeMeta"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: ids and a str map of extras
    MAX_BYTES: ClassVar[int] = 1 * 2**20
    MAX_ITEMS: ClassVar[int] = 1024
    episode_id: str
    task: str
    cell: str
    source: Source
    n_steps: int
    policy_version: str = "none"
    env_success: bool | None = None
    """The simulator's ground truth at the end, where there is one."""
    seed: int | None = None
    round: int = 0
    run_id: str = "adhoc"
    config_hash: str = ""
    control_hz: float = 20.0
    operator_s: float = 0.0
    """Human (or simulated operator) time spent producing this episode, seconds."""
    started_unix_ns: int = 0
    ended_unix_ns: int = 0
    extra: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("episode_id", "task", "cell", "run_id"):
            check_id(getattr(self, name), name)
        check_id(self.policy_version, "policy_version")
        checks.one_of(self.source, SOURCES, "source")
        checks.non_negative_int(self.n_steps, "n_steps")
        checks.non_negative_int(self.round, "round")
        checks.finite_float(self.control_hz, "control_hz", 0.0, 10_000.0)
        checks.finite_float(self.operator_s, "operator_s", 0.0)
        checks.str_map(self.extra, "extra")


@dataclass(frozen=True)
class StepBlock:
    """n consecutive steps: what the cell saw and what was done, with monotonic times."""

    TYPE: ClassVar[str] = "StepBlock"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = CHUNK_BYTES
    MAX_ITEMS: ClassVar[int] = 1024
    t_ns: np.ndarray  # type: ignore[type-arg]
    """(n,) int64 monotonic time of each observation, ns."""
    actions: np.ndarray  # type: ignore[type-arg]
    """(n, Da) float, finite: the action executed after each observation."""
    obs: Mapping[str, np.ndarray]  # type: ignore[type-arg]
    """key -> (n, ...) arrays (images n,H,W,3 uint8)."""
    states: np.ndarray | None = None  # type: ignore[type-arg]
    """(n, S) float64 flat simulator state before each action, in simulation."""
    rewards: np.ndarray | None = None  # type: ignore[type-arg]
    """(n,) float reward after each action, where the cell has one."""

    def __post_init__(self) -> None:
        checks.times_ns(self.t_ns, "t_ns")
        n = self.t_ns.shape[0]
        checks.array(self.actions, "actions", ndim=2, kinds="f", finite=True)
        if self.actions.shape[0] != n:
            raise ValidationError(f"actions has {self.actions.shape[0]} rows for {n} steps")
        for key, arr in self.obs.items():
            check_id(key, "observation key")
            checks.array(arr, f"obs[{key!r}]", finite=True)
            if arr.ndim < 1 or arr.shape[0] != n:
                raise ValidationError(f"obs[{key!r}] has shape {arr.shape} for {n} steps")
        if self.states is not None:
            checks.array(self.states, "states", ndim=2, kinds="f", finite=True)
            if self.states.shape[0] != n:
                raise ValidationError(f"states has {self.states.shape[0]} rows for {n} steps")
        if self.rewards is not None:
            checks.array(self.rewards, "rewards", ndim=1, kinds="f", finite=True)
            if self.rewards.shape[0] != n:
                raise ValidationError(f"rewards has {self.rewards.shape[0]} rows for {n} steps")

    @property
    def n_steps(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class EpisodeChunk:
    """One chunk of an episode, sent as a query to ``Keys.ingest(episode_id, seq)``.

    Chunks 0..final carry step blocks in order; the final chunk also carries the metadata and
    the initial state and commits the episode. Ingest is idempotent on (episode_id, seq).
    """

    TYPE: ClassVar[str] = "EpisodeChunk"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = EPISODE_CHUNK_BYTES
    MAX_ITEMS: ClassVar[int] = 4096
    episode_id: str
    seq: int
    final: bool
    steps: StepBlock
    meta: EpisodeMeta | None = None
    initial_state: InitialState | None = None

    def __post_init__(self) -> None:
        check_id(self.episode_id, "episode_id")
        checks.non_negative_int(self.seq, "seq")
        if self.final != (self.meta is not None):
            raise ValidationError("the final chunk, and only it, carries the episode metadata")
        if self.meta is not None and self.meta.episode_id != self.episode_id:
            raise ValidationError("metadata episode_id differs from the chunk's")


AckStatus = Literal["stored", "duplicate", "committed", "incomplete", "rejected"]


@dataclass(frozen=True)
class IngestAck:
    """The store's reply to one chunk. ``committed`` is the only status that ends the spool entry.

    ``incomplete``: the final chunk arrived but chunks ``missing`` did not (resend them, then the
    final one again). ``rejected``: the chunk can never be accepted (``reason`` says why).
    """

    TYPE: ClassVar[str] = "IngestAck"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: ``missing`` may list every chunk of a large episode
    MAX_BYTES: ClassVar[int] = 2 * 2**20
    MAX_ITEMS: ClassVar[int] = 2**17
    episode_id: str
    seq: int
    status: AckStatus
    missing: tuple[int, ...] = ()
    reason: str = ""


@dataclass(frozen=True)
class EpisodeCommitted:
    """Event on ``Keys.committed(episode_id)``: the episode is durable and visible."""

    TYPE: ClassVar[str] = "EpisodeCommitted"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 1 * 2**20 + 64 * 2**10
    MAX_ITEMS: ClassVar[int] = 1024
    meta: EpisodeMeta
    size_bytes: int
    sha256: str
    committed_unix_ns: int
