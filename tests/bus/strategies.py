"""Hypothesis strategies for every bus message (valid instances)."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, Union

import numpy as np
from hypothesis import strategies as st

from bus import messages as m
from bus.errors import MessageError

IDS = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_-]{0,20}", fullmatch=True)
TEXT = st.text(max_size=30)
FINITE = st.floats(min_value=0.0, max_value=1.0, allow_nan=False)
INTS = st.integers(min_value=0, max_value=2**40)
DTYPES = st.sampled_from(["<f4", "<f8", "|u1", "<i8", "<i4", "|b1"])


def arrays(n: int | None = None, dtype: str | None = None, ndim: int = 2) -> st.SearchStrategy:
    dt = st.just(dtype) if dtype else DTYPES
    first = st.just(n) if n is not None else st.integers(0, 4)

    @st.composite
    def build(draw: Any) -> np.ndarray:
        d = np.dtype(draw(dt))
        shape = (draw(first),) + tuple(draw(st.integers(1, 3)) for _ in range(ndim - 1))
        size = int(np.prod(shape))
        if d.kind == "f":
            vals = draw(st.lists(st.floats(-1e6, 1e6, width=32), min_size=size, max_size=size))
        elif d.kind == "b":
            vals = draw(st.lists(st.booleans(), min_size=size, max_size=size))
        else:
            vals = draw(st.lists(st.integers(0, 100), min_size=size, max_size=size))
        return np.array(vals, dtype=d).reshape(shape)

    return build()


@st.composite
def step_blocks(draw: Any) -> m.StepBlock:
    n = draw(st.integers(0, 5))
    keys = draw(st.lists(IDS, max_size=3, unique=True))
    return m.StepBlock(
        t_ns=np.arange(n, dtype=np.int64) * draw(st.integers(1, 10**8)),
        actions=draw(arrays(n, "<f4", 2)),
        obs={k: draw(arrays(n, None, draw(st.integers(1, 4)))) for k in keys},
        states=draw(st.none() | arrays(n, "<f8", 2)),
        rewards=draw(st.none() | arrays(n, "<f8", 1)),
    )


@st.composite
def robot_actions(draw: Any) -> m.RobotActions:
    n = draw(st.integers(0, 8))
    start = draw(st.integers(0, 2**40))
    return m.RobotActions(
        cell=draw(IDS),
        seq=draw(st.integers(0, 100)),
        actions=draw(arrays(n, "<f4", 2)),
        t_ns=start + np.arange(n, dtype=np.int64) * draw(st.integers(1, 10**8)),
        obs_seq=draw(st.integers(0, 100)),
    )


def initial_states() -> st.SearchStrategy:
    return st.builds(
        m.InitialState,
        task=IDS,
        flat_state=arrays(None, "<f8", 1),
        model_xml=TEXT,
        seed=st.none() | INTS,
        extra=st.dictionaries(IDS, arrays(None, "<f8", 1), max_size=2),
    )


def _for_type(tp: Any) -> st.SearchStrategy:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        return st.one_of(*[_for_type(a) for a in typing.get_args(tp)])
    if tp is type(None):
        return st.none()
    if origin is Literal:
        return st.sampled_from(typing.get_args(tp))
    if tp is m.StepBlock:
        return step_blocks()
    if tp is m.InitialState:
        return initial_states()
    if dataclasses.is_dataclass(tp):
        return messages_of(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(_for_type(args[0]), max_size=3).map(tuple)
        return st.tuples(*[_for_type(a) for a in args])
    if origin in (dict, typing.Mapping) or str(origin).endswith("Mapping'>"):
        _, val = typing.get_args(tp)
        return st.dictionaries(IDS, _for_type(val), max_size=3)
    if tp is np.ndarray:
        return arrays(None, None, 2)
    return {
        bool: st.booleans(),
        int: st.integers(1, 8),
        float: FINITE,
        str: IDS,
        bytes: st.binary(max_size=64),
    }[tp]


def _try_build(cls: type, kwargs: dict) -> Any:
    try:
        return cls(**kwargs)
    except MessageError:
        return None


def messages_of(cls: type) -> st.SearchStrategy:
    """Valid instances of ``cls`` (field strategies from the type hints, invalid ones filtered)."""
    if cls is m.StepBlock:
        return step_blocks()
    if cls is m.InitialState:
        return initial_states()
    if cls is m.RobotActions:
        return robot_actions()
    hints = typing.get_type_hints(cls)
    fields = {
        f.name: (
            st.just(64 * "a")
            if f.name == "sha256"
            else st.sampled_from(m.ACTION_SPACES)
            if f.name == "action_space"
            else st.just(False)
            if (cls is m.EpisodeChunk and f.name == "final")
            else _for_type(hints[f.name])
        )
        for f in dataclasses.fields(cls)
    }
    if cls is m.EpisodeChunk:
        fields["meta"] = st.none()
    return (
        st.fixed_dictionaries(fields)
        .map(lambda kw: _try_build(cls, kw))
        .filter(lambda x: x is not None)
    )


def equal(a: Any, b: Any) -> bool:
    """Deep equality that understands numpy arrays (dtype, shape and bytes)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, typing.Mapping):
        return (
            isinstance(b, typing.Mapping)
            and a.keys() == b.keys()
            and all(equal(a[k], b[k]) for k in a)
        )
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(map(equal, a, b))
    return type(a) is type(b) and a == b
