"""Hostile array shapes, sizes, dtypes and nesting: the codec answers a typed MessageError, never
a plain ValueError from numpy (the contract subscribers rely on; issue 17)."""

from __future__ import annotations

from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus import codec
from bus import messages as m
from bus.errors import LimitError, MessageError, SchemaError
from tests.bus import samples

I64_MAX, U64_MAX = 2**63 - 1, 2**64 - 1


def _actions(raw: list) -> bytes:
    body = {"t_ns": ["<i8", [0], b""], "actions": raw, "obs": {}}
    return msgpack.packb({"v": 1, "type": "StepBlock", "body": body}, use_bin_type=True)


@pytest.mark.parametrize(
    ("raw", "error"),
    [
        pytest.param(["<f4", [0, I64_MAX], b""], LimitError, id="zero-size-dim-int64-max"),
        pytest.param(["<f4", [0, 2**63], b""], LimitError, id="zero-size-dim-over-int64"),
        pytest.param(["<f4", [0, U64_MAX], b""], LimitError, id="zero-size-dim-uint64-max"),
        pytest.param(
            ["|u1", [2**62, 0, 4], b""], LimitError, id="zero-size-product-overflows-numpy"
        ),
        pytest.param(["<f4", [0, 2**27], b""], LimitError, id="zero-size-dim-over-the-limit"),
        pytest.param(["<f8", [2**40, 2**40], b""], LimitError, id="huge-product"),
        pytest.param(["<f4", [0, -1], b""], SchemaError, id="negative-dim"),
        pytest.param(["<f4", [-(2**63)], b""], SchemaError, id="int64-min-dim"),
        pytest.param(["<f4", [0] * 7, b""], SchemaError, id="too-many-dims"),
        pytest.param(["<f4", [0, 1.5], b""], SchemaError, id="float-dim"),
        pytest.param(["<f4", [0, True], b""], SchemaError, id="bool-dim"),
        pytest.param(["<f4", [0, "7"], b""], SchemaError, id="str-dim"),
        pytest.param(["<f4", [[0]], b""], SchemaError, id="nested-dim"),
        pytest.param(["<f4", 0, b""], SchemaError, id="shape-not-a-list"),
        pytest.param(["<f4", [0, 7], b"\0" * 4], SchemaError, id="bytes-for-a-zero-size-shape"),
        pytest.param(["<f4", [1, 7], b"\0" * 27], SchemaError, id="bytes-short-of-the-shape"),
        pytest.param(["<f4", [1, 7], b"\0" * 29], SchemaError, id="bytes-past-the-shape"),
        pytest.param(["<f4", [1, 7], "x" * 28], SchemaError, id="data-not-bytes"),
        pytest.param(["|O", [0, 7], b""], SchemaError, id="object-dtype"),
        pytest.param([">f4", [0, 7], b""], SchemaError, id="big-endian-dtype"),
        pytest.param(["<c16", [0, 7], b""], SchemaError, id="complex-dtype"),
        pytest.param([b"<f4", [0, 7], b""], SchemaError, id="dtype-as-bytes"),
        pytest.param(["<f4", [0, 7]], SchemaError, id="two-element-array"),
        pytest.param([[[[[[["<f4", [0, 7], b""]]]]]]], SchemaError, id="array-nested-in-lists"),
        pytest.param({"dtype": "<f4", "shape": [0, 7]}, SchemaError, id="array-as-a-map"),
    ],
)
def test_hostile_array_gives_its_typed_error(raw: list, error: type) -> None:
    with pytest.raises(error):
        codec.decode(_actions(raw))


def test_a_zero_size_array_within_the_limits_still_decodes() -> None:
    out = codec.decode(_actions(["<f4", [0, 7], b""]), m.StepBlock)
    assert out.actions.shape == (0, 7)


def _array_paths(tree: Any, path: tuple = ()) -> list[tuple]:
    """Paths of every ``[dtype, shape, bytes]`` array in an unpacked message tree."""
    if (
        isinstance(tree, list)
        and len(tree) == 3
        and tree[0] in codec.ALLOWED_DTYPES
        and isinstance(tree[1], list)
        and isinstance(tree[2], bytes)
    ):
        return [path]
    items = (
        tree.items()
        if isinstance(tree, dict)
        else enumerate(tree)
        if isinstance(tree, list)
        else ()
    )
    return [p for k, v in items for p in _array_paths(v, path + (k,))]


TREES = [(type(s), msgpack.unpackb(codec.encode(s), raw=False)) for s in samples.SAMPLES]
WITH_ARRAYS = [(cls, tree, p) for cls, tree in TREES for p in _array_paths(tree)]
DIMS = st.one_of(st.integers(-(2**63), U64_MAX), st.sampled_from([0, 1, 2**31, I64_MAX, 2**63]))


def test_the_samples_hold_arrays_of_many_message_types() -> None:
    assert len({cls for cls, _, _ in WITH_ARRAYS}) >= 6


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    case=st.sampled_from(WITH_ARRAYS),
    shape=st.lists(DIMS, max_size=8),
    dtype=st.sampled_from(sorted(codec.ALLOWED_DTYPES)),
    data=st.binary(max_size=64),
)
def test_any_shape_in_any_array_field_gives_a_typed_error_or_a_message(
    case, shape, dtype, data
) -> None:
    cls, tree, path = case
    node = body = msgpack.unpackb(msgpack.packb(tree), raw=False)  # a deep copy
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = [dtype, shape, data]
    try:
        out = codec.decode(msgpack.packb(body, use_bin_type=True), cls)
    except MessageError:
        return
    assert isinstance(out, cls)
    codec.encode(out)


@settings(max_examples=100, deadline=None)
@given(depth=st.integers(1, 200_000), kind=st.sampled_from([b"\x91", b"\x81\xa1k"]))
def test_any_nesting_depth_gives_a_typed_error(depth: int, kind: bytes) -> None:
    head = b"\x83\xa1v\x01\xa4type\xaaStepBlock\xa4body"
    with pytest.raises(MessageError):
        codec.decode(head + kind * depth + b"\x01")
