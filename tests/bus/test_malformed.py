"""Hostile and malformed input: always a typed MessageError, never a crash or a hang."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import codec
from bus import messages as m
from bus.errors import (
    DecodeError,
    InvalidId,
    LimitError,
    MessageError,
    SchemaError,
    ValidationError,
)
from tests.bus import samples

CHUNK = samples.SAMPLES[4]  # a final EpisodeChunk with images
GOOD = codec.encode(CHUNK)


def envelope(body: dict, type_: str = "Tag", v: int = 1) -> bytes:
    return msgpack.packb({"v": v, "type": type_, "body": body}, use_bin_type=True)


TAG = {"episode_id": "e1", "label": "success", "score": 1.0, "detector": "env"}


@pytest.mark.parametrize("cut", [0, 1, 5, len(GOOD) // 2, len(GOOD) - 1])
def test_truncated_bytes(cut: int) -> None:
    with pytest.raises(DecodeError):
        codec.decode(GOOD[:cut])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_garbage_bytes_give_typed_errors(data: bytes) -> None:
    try:
        codec.decode(data)
    except MessageError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, len(GOOD) - 1), st.integers(0, 255))
def test_flipped_byte_gives_typed_error_or_valid_message(pos: int, value: int) -> None:
    data = bytearray(GOOD)
    data[pos] = value
    try:
        out = codec.decode(bytes(data))
    except MessageError:
        return
    assert isinstance(out, tuple(m.MESSAGE_TYPES))


def test_not_an_envelope() -> None:
    for obj in ([1, 2], {"v": 1}, {"v": 1, "type": "Tag", "body": {}, "x": 1}, 5, "s"):
        with pytest.raises(DecodeError):
            codec.decode(msgpack.packb(obj))


def test_unknown_type_and_version() -> None:
    with pytest.raises(SchemaError, match="unknown message type"):
        codec.decode(envelope(TAG, "Nope"))
    with pytest.raises(SchemaError, match="version 99 unknown"):
        codec.decode(envelope(TAG, "Tag", 99))
    with pytest.raises(DecodeError):
        codec.decode(envelope(TAG, "Tag", True))  # type: ignore[arg-type]


def test_wrong_types_and_fields() -> None:
    with pytest.raises(SchemaError, match="score"):
        codec.decode(envelope({**TAG, "score": "high"}))
    with pytest.raises(SchemaError, match="label"):
        codec.decode(envelope({**TAG, "label": "maybe"}))
    with pytest.raises(SchemaError, match="unknown field"):
        codec.decode(envelope({**TAG, "evil": 1}))
    with pytest.raises(SchemaError, match="missing field"):
        codec.decode(envelope({"episode_id": "e1"}))
    with pytest.raises(SchemaError):
        codec.decode(envelope({**TAG, "score": True}))  # bool is not a float


def test_nan_and_range_rejected() -> None:
    with pytest.raises(ValidationError, match="score"):
        codec.decode(envelope({**TAG, "score": math.nan}))
    with pytest.raises(ValidationError, match="score"):
        codec.decode(envelope({**TAG, "score": 1.5}))


def _block_body(actions: np.ndarray, n: int) -> dict:
    return {
        "t_ns": ["<i8", [n], np.arange(n, dtype="<i8").tobytes()],
        "actions": [actions.dtype.str, list(actions.shape), actions.tobytes()],
        "obs": {},
    }


def test_nan_action_rejected() -> None:
    a = np.zeros((2, 7), np.float32)
    a[1, 3] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        codec.decode(envelope(_block_body(a, 2), "StepBlock"))
    a[1, 3] = np.inf
    with pytest.raises(ValidationError, match="NaN or inf"):
        codec.decode(envelope(_block_body(a, 2), "StepBlock"))


def test_shape_mismatch_rejected() -> None:
    with pytest.raises(ValidationError, match="rows"):
        codec.decode(envelope(_block_body(np.zeros((3, 7), np.float32), 2), "StepBlock"))
    body = _block_body(np.zeros((2, 7), np.float32), 2)
    body["actions"][1] = [2, 8]  # bytes no longer fill the shape
    with pytest.raises(SchemaError, match="do not fill"):
        codec.decode(envelope(body, "StepBlock"))


def test_bad_dtype_rejected() -> None:
    body = _block_body(np.zeros((2, 7), np.float32), 2)
    body["actions"][0] = "|O"
    with pytest.raises(SchemaError, match="not allowed"):
        codec.decode(envelope(body, "StepBlock"))


def test_oversized_array_and_message() -> None:
    small = codec.Limits(max_array_bytes=1000, max_message_bytes=10**9)
    body = _block_body(np.zeros((100, 7), np.float32), 100)
    with pytest.raises(LimitError):
        codec.decode(envelope(body, "StepBlock"), limits=small)
    with pytest.raises(LimitError):
        codec.decode(GOOD, limits=codec.Limits(max_message_bytes=100))
    # a shape claiming petabytes is refused before any allocation
    body["actions"] = ["<f4", [2**30, 2**20], b""]
    with pytest.raises(LimitError):
        codec.decode(envelope(body, "StepBlock"))


def test_deep_nesting_and_huge_collections() -> None:
    deep = b"\x83\xa1v\x01\xa4type\xa3Tag\xa4body" + b"\x91" * 100_000 + b"\x01"
    with pytest.raises(MessageError):
        codec.decode(deep)
    deep_maps = b"\x83\xa1v\x01\xa4type\xa3Tag\xa4body" + b"\x81\xa1k" * 100_000 + b"\x01"
    with pytest.raises(MessageError):
        codec.decode(deep_maps)
    with pytest.raises(LimitError):
        codec.decode(envelope({**TAG, "reason": "x"}), limits=codec.Limits(max_str_len=0))


@pytest.mark.parametrize(
    "bad", ["*", "**", "a/**", "../x", "a/b", "$*", "..", "", "x" * 200, "a b", ".hidden", "é"]
)
def test_hostile_ids_rejected(bad: str) -> None:
    with pytest.raises(InvalidId):
        codec.decode(envelope({**TAG, "episode_id": bad}))


def test_ext_types_refused() -> None:
    data = msgpack.packb({"v": 1, "type": "Tag", "body": msgpack.ExtType(1, b"x")})
    with pytest.raises(DecodeError, match="ext"):
        codec.decode(data)
