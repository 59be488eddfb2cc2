"""The header of a checkpoint's safetensors file: parsed and checked without torch.

``safetensors_header`` reads the JSON header of any safetensors bytes; ``header_meta`` returns
autoil's policy metadata (header metadata key ``autoil``, see :mod:`policies.checkpoint`) with
every field the loader reads present and of its type. Both raise only :class:`CheckpointError`,
whatever the bytes; a readable safetensors file that is no policy checkpoint (the learner's
training state, another tool's file) is a :class:`NotACheckpoint` that says what it is.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from typing import Any

FORMAT = "autoil-checkpoint"
FORMAT_VERSION = 1
META_KEY = "autoil"
TRAINING_STATE_FORMAT = "autoil-training-state"
"""``format`` in the header metadata of the learner's resumable training state (learner.state)."""
MAX_HEADER_BYTES = 100 * 2**20
_META_FIELDS: dict[str, type] = {
    "policy": str,
    "algorithm": str,
    "spec": dict,
    "config": dict,
    "step": int,
    "parents": list,
    "metrics": dict,
    "n_parameters": int,
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, tampered with, or inconsistent."""


class NotACheckpoint(CheckpointError):
    """A readable safetensors file that is no policy checkpoint; ``kind`` says what it is:
    ``training_state`` (the learner's resumable state) or ``foreign`` (no autoil metadata)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def safetensors_header(blob: bytes) -> dict[str, Any]:
    """The JSON header of safetensors bytes (u64 LE length + JSON object); CheckpointError."""
    if len(blob) < 8:
        raise CheckpointError(f"not a safetensors file: {len(blob)} bytes, shorter than a header")
    (n,) = struct.unpack("<Q", bytes(blob[:8]))
    if n > min(len(blob) - 8, MAX_HEADER_BYTES):
        raise CheckpointError(
            f"not a safetensors file: header length {n} runs past the "
            f"{len(blob)} bytes (or over {MAX_HEADER_BYTES})"
        )
    try:
        header = json.loads(bytes(blob[8 : 8 + n]))
    except (ValueError, RecursionError) as exc:  # RecursionError: nested too deeply
        why = type(exc).__name__
        raise CheckpointError(f"not a safetensors file: header is not JSON ({why})") from exc
    if not isinstance(header, dict):
        raise CheckpointError("not a safetensors file: header is not a JSON object")
    return header


def _is_training_state(header: Mapping[str, Any], metadata: Mapping[str, Any]) -> bool:
    if metadata.get("format") == TRAINING_STATE_FORMAT:
        return True
    # states written before the marker: learner.state's tensor layout (model./ema./rng.torch)
    names = set(header) - {"__metadata__"}
    return "rng.torch" in names and any(k.startswith("ema.") for k in names)


def header_meta(blob: bytes) -> dict[str, Any]:
    """The ``autoil`` metadata of a safetensors file, parsed from its JSON header and checked."""
    header = safetensors_header(blob)
    metadata = header.get("__metadata__")
    metadata = metadata if isinstance(metadata, dict) else {}
    if _is_training_state(header, metadata):
        raise NotACheckpoint(
            "training_state",
            (
                "this is the learner's resumable training state (training weights, EMA weights, "
                "optimizer moments: what training resumes from), not a policy checkpoint"
            ),
        )
    if META_KEY not in metadata:
        raise NotACheckpoint(
            "foreign",
            (
                "a safetensors file without autoil's policy metadata "
                f"(header key {META_KEY!r}): not a checkpoint written by autoil's learner"
            ),
        )
    try:
        meta = json.loads(metadata[META_KEY])
    except (TypeError, ValueError, RecursionError) as exc:
        why = type(exc).__name__
        raise CheckpointError(f"checkpoint metadata {META_KEY!r} is not JSON ({why})") from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint metadata {META_KEY!r} is not a JSON object")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"unsupported checkpoint format {meta.get('format')!r} v{meta.get('format_version')}"
            f" (this autoil reads {FORMAT!r} v{FORMAT_VERSION})"
        )
    _check_fields(meta)
    return meta


def _check_fields(meta: Mapping[str, Any]) -> None:
    """Every field the loader reads is present and of its JSON type."""
    for key, kind in _META_FIELDS.items():
        if key not in meta:
            raise CheckpointError(f"checkpoint metadata lacks {key!r} (written by another tool?)")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise CheckpointError(
                f"checkpoint metadata {key!r} must be {kind.__name__}, got "
                f"{type(meta[key]).__name__}"
            )
    if meta["step"] < 0 or not all(isinstance(p, str) for p in meta["parents"]):
        raise CheckpointError("checkpoint metadata: step must be >= 0 and parents strings")
    numbers = (
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in meta["metrics"].values()
    )
    if not all(numbers):
        raise CheckpointError("checkpoint metadata: metrics must map names to numbers")
