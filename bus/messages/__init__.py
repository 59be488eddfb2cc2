"""Every message that crosses a process: frozen dataclasses with ``TYPE`` and ``SCHEMA``.

:data:`REGISTRY` maps ``(TYPE, SCHEMA)`` to the class; it is a read-only constant. A schema
change bumps ``SCHEMA`` and keeps the old class decodable (or documents the migration).
"""

from __future__ import annotations

import types
from typing import Any

from bus.messages.episode import (
    SOURCES,
    EpisodeChunk,
    EpisodeCommitted,
    EpisodeMeta,
    IngestAck,
    InitialState,
    StepBlock,
)
from bus.messages.fleet import (
    CellStatus,
    Heartbeat,
    Metrics,
    OperatorRequest,
    OperatorResolution,
    ResetPlan,
    ResetResult,
    Tag,
    Telemetry,
)
from bus.messages.policy import ACTION_SPACES as ACTION_SPACES  # re-export (tests/bus)
from bus.messages.policy import (
    CheckpointAnnouncement,
    PolicySpec,
    TensorSpec,
    TrainRequest,
    TrainResult,
)
from bus.messages.recipe import CellOffer, LeaseReply, LeaseRequest, Trial
from bus.messages.reset import OperatorQueue
from bus.messages.robot import RobotActions, RobotEStop, RobotEStopRelease, RobotObs
from bus.messages.store import (
    BlobChunk,
    BlobPut,
    BlobRead,
    EpisodeList,
    EpisodeQuery,
    EpisodeRow,
    ErrorReply,
    Ok,
)
from bus.messages.success import StationarityAlarm, SuccessRate, SuccessStatus

MESSAGE_TYPES: tuple[type[Any], ...] = (
    InitialState,
    EpisodeMeta,
    StepBlock,
    EpisodeChunk,
    IngestAck,
    EpisodeCommitted,
    EpisodeQuery,
    EpisodeRow,
    EpisodeList,
    BlobRead,
    BlobChunk,
    BlobPut,
    Ok,
    ErrorReply,
    TensorSpec,
    PolicySpec,
    CheckpointAnnouncement,
    TrainRequest,
    TrainResult,
    Tag,
    ResetPlan,
    ResetResult,
    CellStatus,
    OperatorRequest,
    OperatorResolution,
    Telemetry,
    Heartbeat,
    Metrics,
    RobotObs,
    RobotActions,
    RobotEStop,
    RobotEStopRelease,
    StationarityAlarm,
    SuccessRate,
    SuccessStatus,
    OperatorQueue,
    CellOffer,
    LeaseRequest,
    Trial,
    LeaseReply,
)

REGISTRY = types.MappingProxyType({(c.TYPE, c.SCHEMA): c for c in MESSAGE_TYPES})

LARGEST_MESSAGE_BYTES: int = max(c.MAX_BYTES for c in MESSAGE_TYPES)
"""The largest ``MAX_BYTES`` of all messages (an ``EpisodeChunk``'s)."""

__all__ = [c.__name__ for c in MESSAGE_TYPES] + [
    "LARGEST_MESSAGE_BYTES",
    "MESSAGE_TYPES",
    "REGISTRY",
    "SOURCES",
]
