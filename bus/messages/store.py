"""Store queries and replies: listing, reading episodes, checkpoint blobs, error replies."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar, Literal

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id
from bus.messages.episode import SOURCES, Source

MAX_BLOB_CHUNK = 16 * 2**20
MAX_SIDECAR_BYTES = 4 * 2**20
"""Largest checkpoint sidecar JSON a ``BlobPut`` carries (spec, config, metrics: ~10 kB)."""
_SHA256_RE = re.compile(r"[0-9a-f]{64}")


def check_sha256(value: str, what: str = "sha256") -> None:
    if not isinstance(value, str) or not _SHA256_RE.fullmatch(value):
        raise ValidationError(f"{what} must be 64 lowercase hex characters")


@dataclass(frozen=True)
class EpisodeQuery:
    """List committed episodes; every filter is optional; rows are ordered by commit time, then
    episode id (a stable order: committed episodes never change).

    Paging: a reader that pages through a listing whose rows can leave it while it reads (the
    untagged episodes while they are tagged) passes its last row's ``(committed_unix_ns,
    episode_id)`` as the cursor ``after_unix_ns`` / ``after_episode_id`` (keyset paging), not a
    growing ``offset``: a row leaving the set then shifts no unread row past the reader.
    ``episodes.store_client.list_episodes`` does this."""

    TYPE: ClassVar[str] = "EpisodeQuery"
    SCHEMA: ClassVar[int] = 3  # 2: run_id; 3: after_unix_ns, after_episode_id (cursor)
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    task: str | None = None
    source: Source | None = None
    round: int | None = None
    label: Literal["success", "failure", "error", "untagged"] | None = None
    """Newest tag label (``success``, ``failure``, ``error``, or ``untagged``)."""
    policy_version: str | None = None
    run_id: str | None = None
    """Only episodes recorded by this run (``EpisodeMeta.run_id``)."""
    since_unix_ns: int | None = None
    until_unix_ns: int | None = None
    after_unix_ns: int | None = None
    """Cursor: only rows after (``after_unix_ns``, ``after_episode_id``) in the listing's order
    (commit time, then id). Both or neither."""
    after_episode_id: str | None = None
    offset: int = 0
    """Rows to skip (after the cursor, when there is one)."""
    limit: int = 1000

    def __post_init__(self) -> None:
        if (self.after_unix_ns is None) != (self.after_episode_id is None):
            raise ValidationError("after_unix_ns and after_episode_id go together (the cursor)")
        if self.after_unix_ns is not None:
            checks.non_negative_int(self.after_unix_ns, "after_unix_ns")
        if self.after_episode_id is not None:
            check_id(self.after_episode_id, "after_episode_id")
        if self.task is not None:
            check_id(self.task, "task")
        if self.source is not None:
            checks.one_of(self.source, SOURCES, "source")
        if self.label is not None:
            checks.one_of(self.label, ("success", "failure", "error", "untagged"), "label")
        if self.policy_version is not None:
            check_id(self.policy_version, "policy_version")
        if self.run_id is not None:
            check_id(self.run_id, "run_id")
        checks.non_negative_int(self.offset, "offset")
        if not isinstance(self.limit, int) or not 1 <= self.limit <= 10_000:
            raise ValidationError("limit must be an int in [1, 10000]")


@dataclass(frozen=True)
class EpisodeRow:
    """One index row: the episode's metadata fields plus its newest tag."""

    TYPE: ClassVar[str] = "EpisodeRow"
    SCHEMA: ClassVar[int] = 5  # 2: run_id, operator_s, started/ended; 3: stages; 4: collection,
    # reset_target; 5: trial
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    episode_id: str
    task: str
    cell: str
    source: str
    round: int
    policy_version: str
    n_steps: int
    env_success: bool | None
    seed: int | None
    committed_unix_ns: int
    size_bytes: int
    sha256: str
    label: str | None = None
    score: float | None = None
    detector: str | None = None
    run_id: str = ""
    operator_s: float = 0.0
    """Human operator seconds of a demonstration (0 for autonomous rollouts)."""
    started_unix_ns: int = 0
    ended_unix_ns: int = 0
    stages: str = ""
    """The task's stages the episode reached, ``"grasped=12,lifted=30"`` (its
    ``meta.extra["stages"]``, actors.sim.stages); empty: none, or none recorded."""
    collection: str = ""
    """What the episode was collected for (its ``meta.extra["collection"]``: ``actor.collection``,
    e.g. the recipe's ``guided-1`` or ``eval-object_xy_scale-2``); empty: an ordinary collection."""
    reset_target: str = ""
    """The reset target the episode started from (its ``meta.extra["reset_target"]``: ``ep-ID``
    for an explicit state, ``seed-N`` for a rho_0 draw); empty: not started by a reset plan."""
    trial: str = ""
    """The recipe trial the episode ran (its ``meta.extra["trial"]``, ``<stage>-<seed>``, set by
    a cell joined to a fleet recipe); empty: not a leased trial. The first committed episode of a
    trial counts, later ones are duplicates (``episodes.trials.first_per_trial``)."""


@dataclass(frozen=True)
class EpisodeList:
    TYPE: ClassVar[str] = "EpisodeList"
    SCHEMA: ClassVar[int] = 1
    # MAX_BYTES: a page of at most 10,000 rows (EpisodeQuery.limit) of ~0.35-3 kB
    MAX_BYTES: ClassVar[int] = 32 * 2**20
    MAX_ITEMS: ClassVar[int] = 10_000 * 40  # 10,000 rows of up to 39 fields each
    rows: tuple[EpisodeRow, ...]
    total: int
    """Rows matching the query in all, its cursor included (``rows`` is one page of them, from
    its ``offset``)."""


@dataclass(frozen=True)
class BlobRead:
    """Ask for ``length`` bytes at ``offset`` of an episode file or a checkpoint blob."""

    TYPE: ClassVar[str] = "BlobRead"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    name: str
    """Episode id, or ``{policy}.{version}`` for a checkpoint."""
    offset: int = 0
    length: int = 4 * 2**20

    def __post_init__(self) -> None:
        check_id(self.name, "name")
        checks.non_negative_int(self.offset, "offset")
        if not isinstance(self.length, int) or not 1 <= self.length <= MAX_BLOB_CHUNK:
            raise ValidationError(f"length must be in [1, {MAX_BLOB_CHUNK}]")


@dataclass(frozen=True)
class BlobChunk:
    """Bytes of a blob; ``sha256`` and ``total_bytes`` describe the whole blob."""

    TYPE: ClassVar[str] = "BlobChunk"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = MAX_BLOB_CHUNK + 64 * 2**10
    name: str
    offset: int
    data: bytes
    total_bytes: int
    sha256: str

    def __post_init__(self) -> None:
        check_id(self.name, "name")
        check_sha256(self.sha256)
        if len(self.data) > MAX_BLOB_CHUNK:
            raise ValidationError(f"blob chunk over {MAX_BLOB_CHUNK} bytes")


@dataclass(frozen=True)
class BlobPut:
    """Upload one chunk of a checkpoint blob; the one reaching ``total_bytes`` completes it."""

    TYPE: ClassVar[str] = "BlobPut"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = MAX_BLOB_CHUNK + MAX_SIDECAR_BYTES + 64 * 2**10
    name: str
    offset: int
    data: bytes
    total_bytes: int
    sha256: str
    sidecar_json: str = ""

    def __post_init__(self) -> None:
        BlobChunk.__post_init__(self)  # type: ignore[arg-type]
        if len(self.sidecar_json) > MAX_SIDECAR_BYTES:
            raise ValidationError(f"sidecar_json over {MAX_SIDECAR_BYTES} characters")
        if self.offset + len(self.data) > self.total_bytes:
            raise ValidationError("chunk runs past total_bytes")


@dataclass(frozen=True)
class Ok:
    """A positive reply with an optional short detail."""

    TYPE: ClassVar[str] = "Ok"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    detail: str = ""


@dataclass(frozen=True)
class ErrorReply:
    """Every queryable answers bad input with this: ``code`` is stable, ``message`` for people."""

    TYPE: ClassVar[str] = "ErrorReply"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    code: str
    message: str
