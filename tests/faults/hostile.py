"""Generators of hostile input: structure-aware mutations of valid messages' msgpack trees."""

from __future__ import annotations

import copy
from typing import Any

import msgpack
from hypothesis import reject
from hypothesis import strategies as st

HOSTILE_IDS = [
    "../x",
    "..",
    "a/**",
    "**",
    "*",
    "$*",
    "a/b",
    "/abs",
    "",
    " ",
    "x" * 200,
    "é",
    "a\x00b",
    "a?b",
    "a#b",
    ".hidden",
    "-",
    "con:1",
]
HOSTILE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=40),
    st.sampled_from(HOSTILE_IDS),
    st.binary(max_size=64),
    st.lists(st.integers(-5, 5), max_size=6),
    st.dictionaries(st.text(max_size=6), st.integers(), max_size=3),
    st.just([[[[[[]]]]]]),
    st.just(["<f4", [2**31, 2**31], b""]),
    st.just(["<f8", [-1], b""]),
    st.just(["O", [1], b"x"]),
    st.just(["<f4", [3], b"\0" * 12]),
)


def _paths(tree: Any, path: tuple = ()) -> list[tuple]:
    out = [path]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, path + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _paths(v, path + (i,))
    return out


def _set(tree: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    node = tree
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return tree


@st.composite
def mutated(draw: Any, encoded: bytes) -> bytes:
    """``encoded`` (a valid message) with 1-3 of its values replaced, deleted or added to."""
    tree = msgpack.unpackb(encoded, raw=False, strict_map_key=False)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(tree)
        path = draw(st.sampled_from(paths))
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        node = tree
        for p in path[:-1]:
            node = node[p]
        if action == "delete" and path and isinstance(node, dict):
            node.pop(path[-1], None)
        elif action == "add" and path and isinstance(node, dict):
            node[draw(st.text(max_size=8))] = copy.deepcopy(draw(HOSTILE))
        else:
            tree = _set(tree, path, copy.deepcopy(draw(HOSTILE)))
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):  # e.g. an int msgpack cannot hold
        reject()


def flipped(draw_bytes: bytes, positions: list[int], values: list[int]) -> bytes:
    data = bytearray(draw_bytes)
    for p, v in zip(positions, values):
        data[p % len(data)] = v
    return bytes(data)
