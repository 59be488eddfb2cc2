"""The msgpack codec: frozen dataclasses <-> bytes, driven by the dataclasses' type hints.

Wire form: a msgpack map ``{"v": schema_version, "type": type_name, "body": {field: value}}``.
Numpy arrays travel as ``[dtype_str, shape, raw_bytes]`` (little-endian, C order); decoding wraps
the received bytes with ``np.frombuffer`` (zero-copy, read-only). Because the codec knows each
field's type from the schema, arrays need no marker and nothing on the wire can make the decoder
build an object it was not asked for (no pickle, no ext types).

Bounded decoding: every message class declares ``MAX_BYTES``, the largest encoded message of its
type that a legitimate sender produces, and may declare ``MAX_ITEMS``, the most entries of all its
lists and maps together (:data:`DEFAULT_MAX_ITEMS` otherwise). :func:`decode` knows the classes
it accepts before it unpacks anything: bytes over their ``MAX_BYTES`` are refused unread, and
msgpack unpacks with limits taken from the same caps, so no input can make the decoder build a
tree much larger than the cap (a 64 KiB ``Tag`` of empty maps would otherwise become ~4 MB of
Python objects, a 256 MiB one ~17 GB). :func:`encode` refuses to build a message over its cap,
so a sender learns of it instead of its receiver dropping it.

Pure functions: :func:`encode`, :func:`decode`. Every failure raises a
:class:`bus.errors.MessageError`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, Union, cast

import msgpack
import numpy as np

from bus.errors import DecodeError, LimitError, MessageError, SchemaError, ValidationError

T = TypeVar("T")

ALLOWED_DTYPES = frozenset(
    np.dtype(d).str
    for d in ("bool", "u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8")
)


@dataclass(frozen=True)
class Limits:
    """Size limits applied on decode (everything an outsider controls is bounded)."""

    max_message_bytes: int = 256 * 2**20
    """Largest encoded message accepted, bytes."""
    max_array_bytes: int = 128 * 2**20
    """Largest single array, bytes."""
    max_array_ndim: int = 6
    """Most dimensions of one array."""
    max_str_len: int = 4 * 2**20
    """Longest string, characters (model XML of a scene can be ~1 MB)."""
    max_items: int = 100_000
    """Most entries of one list or map."""


DEFAULT_LIMITS = Limits()

DEFAULT_MAX_ITEMS = 256
"""``MAX_ITEMS`` of a message class that declares none: enough for the fields of any of our
dataclasses (nested ones included) and a few short collections."""


@dataclass(frozen=True)
class Caps:
    """The decode limits of one message class (its ``MAX_BYTES`` and ``MAX_ITEMS``)."""

    name: str
    max_bytes: int
    """Largest encoded message, bytes."""
    max_items: int
    """Most entries of all lists and maps of one message together (the envelope's included)."""


def caps_of(cls: type) -> Caps:
    """``cls``'s declared caps; SchemaError when it declares no positive int ``MAX_BYTES``."""
    return _caps_of(cls)


@functools.lru_cache(maxsize=256)
def _caps_of(cls: Any) -> Caps:  # cached: ~1.6 us a class, twice per decode otherwise
    max_bytes = getattr(cls, "MAX_BYTES", None)
    max_items = getattr(cls, "MAX_ITEMS", DEFAULT_MAX_ITEMS)
    for what, value in (("MAX_BYTES", max_bytes), ("MAX_ITEMS", max_items)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise SchemaError(f"{cls.__name__} declares no positive int {what} ({value!r})")
    return Caps(cls.__name__, cast(int, max_bytes), cast(int, max_items))


def _caps_of_any(classes: tuple[type, ...], name: str) -> Caps:
    """The widest caps among ``classes`` (a decode that accepts any of them)."""
    caps = [caps_of(c) for c in classes]
    return Caps(name, max(c.max_bytes for c in caps), max(c.max_items for c in caps))


@dataclass(frozen=True)
class _Schema:
    cls: type
    hints: Mapping[str, Any]
    required: frozenset[str]


@functools.lru_cache(maxsize=256)
def schema_of(cls: type) -> _Schema:
    """The resolved field types of a message dataclass (cached per class: resolving the type
    hints took ~0.4 ms, three times per episode chunk decoded)."""
    if not dataclasses.is_dataclass(cls):
        raise SchemaError(f"{cls!r} is not a message dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}
    required = frozenset(
        f.name
        for f in dataclasses.fields(cls)
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )
    return _Schema(cls, types.MappingProxyType(fields), required)


# ---------------------------------------------------------------------------------------------
# encoding
# ---------------------------------------------------------------------------------------------
def _encode_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        arr = value
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        if arr.dtype.str not in ALLOWED_DTYPES:
            raise SchemaError(f"array dtype {arr.dtype} cannot travel on the bus")
        arr = np.ascontiguousarray(arr)
        # numpy's stubs give ndarray __buffer__ only on Python >= 3.12; it is a buffer on 3.11
        data = memoryview(arr).cast("B") if arr.size else b""  # type: ignore[arg-type]
        return [arr.dtype.str, list(arr.shape), data]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _encode_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_encode_value(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _encode_value(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(msg: Any) -> bytes:
    """Encode a message dataclass (with ``TYPE`` and ``SCHEMA`` class attributes) to bytes."""
    cls = type(msg)
    type_name = getattr(cls, "TYPE", None)
    version = getattr(cls, "SCHEMA", None)
    if not type_name or not isinstance(version, int):
        raise SchemaError(f"{cls.__name__} is not a bus message (needs TYPE and SCHEMA)")
    envelope = {"v": version, "type": type_name, "body": _encode_value(msg)}
    data = cast(bytes, msgpack.packb(envelope, use_bin_type=True))
    cap = caps_of(cls).max_bytes
    if len(data) > cap:
        raise LimitError(
            f"{cls.__name__}: encoded message of {len(data)} bytes exceeds "
            f"{cls.__name__}.MAX_BYTES = {cap}; its receivers would refuse it"
        )
    return data


# ---------------------------------------------------------------------------------------------
# decoding
# ---------------------------------------------------------------------------------------------
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp)


def _decode_array(raw: Any, path: str, limits: Limits) -> np.ndarray[Any, Any]:
    if not isinstance(raw, list) or len(raw) != 3:
        raise SchemaError(f"{path}: expected an array [dtype, shape, bytes]")
    dtype_s, shape, data = raw
    if not isinstance(dtype_s, str) or dtype_s not in ALLOWED_DTYPES:
        raise SchemaError(f"{path}: dtype {dtype_s!r} is not allowed")
    if (
        not isinstance(shape, list)
        or len(shape) > limits.max_array_ndim
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise SchemaError(f"{path}: bad array shape {shape!r}")
    if not isinstance(data, bytes):
        raise SchemaError(f"{path}: array data must be bytes")
    dtype = np.dtype(dtype_s)
    # every dimension on its own must fit the limit: a zero-size array may otherwise claim a
    # dimension numpy cannot hold ([0, 2**63-1]), which the product below would not catch
    widest = max(shape, default=0) * dtype.itemsize
    if widest > limits.max_array_bytes:
        raise LimitError(
            f"{path}: array dimension of {widest} bytes exceeds "
            f"{limits.max_array_bytes} (shape {shape})"
        )
    n_bytes = math.prod(shape) * dtype.itemsize
    if n_bytes > limits.max_array_bytes:
        raise LimitError(f"{path}: array of {n_bytes} bytes exceeds {limits.max_array_bytes}")
    if len(data) != n_bytes:
        raise SchemaError(f"{path}: {len(data)} data bytes do not fill shape {shape} of {dtype}")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as exc:  # not reachable with the checks above; the contract holds anyway
        raise SchemaError(f"{path}: shape {shape} of {dtype}: {exc}") from exc


def _decode_value(raw: Any, tp: Any, path: str, limits: Limits) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return raw
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if raw is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _decode_value(raw, arg, path, limits)
            except MessageError as exc:
                errors.append(str(exc))
        raise SchemaError(f"{path}: matches none of {tp}: {'; '.join(errors)}")
    if origin is Literal:
        if raw not in typing.get_args(tp) or isinstance(raw, bool) != any(
            isinstance(a, bool) for a in typing.get_args(tp)
        ):
            raise SchemaError(f"{path}: {raw!r} is not one of {typing.get_args(tp)}")
        return raw
    if tp is np.ndarray:
        return _decode_array(raw, path, limits)
    if dataclasses.is_dataclass(tp):
        return _decode_fields(raw, schema_of(cast(type, tp)), path, limits)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(raw, list):
            raise SchemaError(f"{path}: expected a list, got {type(raw).__name__}")
        if len(raw) > limits.max_items:
            raise LimitError(f"{path}: {len(raw)} items exceed {limits.max_items}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(
                _decode_value(v, args[0], f"{path}[{i}]", limits) for i, v in enumerate(raw)
            )
        if len(args) != len(raw):
            raise SchemaError(f"{path}: expected {len(args)} items, got {len(raw)}")
        return tuple(
            _decode_value(v, a, f"{path}[{i}]", limits)
            for i, (v, a) in enumerate(zip(raw, args, strict=True))
        )
    if origin in (dict, Mapping, typing.Mapping) or tp is dict:
        key_t, val_t = typing.get_args(tp) or (str, Any)
        if not isinstance(raw, dict):
            raise SchemaError(f"{path}: expected a map, got {type(raw).__name__}")
        if len(raw) > limits.max_items:
            raise LimitError(f"{path}: {len(raw)} entries exceed {limits.max_items}")
        out = {}
        for k, v in raw.items():
            k2 = _decode_value(k, key_t, f"{path}.<key>", limits)
            out[k2] = _decode_value(v, val_t, f"{path}.{k2}", limits)
        return types.MappingProxyType(out)
    return _decode_scalar(raw, tp, path, limits)


def _decode_scalar(raw: Any, tp: Any, path: str, limits: Limits) -> Any:
    if tp is bool:
        if not isinstance(raw, bool):
            raise SchemaError(f"{path}: expected bool, got {type(raw).__name__}")
        return raw
    if tp is int:
        if not isinstance(raw, int) or isinstance(raw, bool):
            raise SchemaError(f"{path}: expected int, got {type(raw).__name__}")
        return raw
    if tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise SchemaError(f"{path}: expected float, got {type(raw).__name__}")
        return float(raw)
    if tp is str:
        if not isinstance(raw, str):
            raise SchemaError(f"{path}: expected str, got {type(raw).__name__}")
        if len(raw) > limits.max_str_len:
            raise LimitError(
                f"{path}: string of {len(raw)} characters exceeds {limits.max_str_len}"
            )
        return raw
    if tp is bytes:
        if not isinstance(raw, bytes):
            raise SchemaError(f"{path}: expected bytes, got {type(raw).__name__}")
        return raw
    raise SchemaError(f"{path}: the codec cannot decode type {_type_name(tp)}")


def _decode_fields(raw: Any, schema: _Schema, path: str, limits: Limits) -> Any:
    if not isinstance(raw, dict):
        raise SchemaError(f"{path}: expected a map of fields, got {type(raw).__name__}")
    unknown = set(raw) - set(schema.hints)
    if unknown:
        raise SchemaError(f"{path}: unknown field(s) {sorted(map(str, unknown))}")
    missing = schema.required - set(raw)
    if missing:
        raise SchemaError(f"{path}: missing field(s) {sorted(missing)}")
    kwargs = {
        name: _decode_value(value, schema.hints[name], f"{path}.{name}", limits)
        for name, value in raw.items()
    }
    try:
        return schema.cls(**kwargs)
    except MessageError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValidationError(f"{path}: {exc}") from exc


class _TooManyItems(Exception):
    """Raised by the unpack hooks of :func:`_unpack` (turned into a LimitError)."""


def _unpack(data: bytes | bytearray | memoryview, caps: Caps, limits: Limits) -> Any:
    """The msgpack tree of ``data``, within ``caps`` (checked before anything is unpacked) and
    ``limits`` (the ceilings of every type)."""
    max_bytes = min(caps.max_bytes, limits.max_message_bytes)
    if len(data) > max_bytes:
        raise LimitError(
            f"{caps.name}: message of {len(data)} bytes exceeds its limit of {max_bytes} bytes"
        )
    per_container = min(caps.max_items, limits.max_items)
    left = caps.max_items  # entries of all lists and maps together (counted as each completes)

    def count(container: Any) -> Any:
        nonlocal left
        left -= len(container)
        if left < 0:
            raise _TooManyItems
        return container

    def no_ext(code: int, _data: bytes) -> Any:
        raise DecodeError(f"msgpack ext type {code} is not allowed")

    try:
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=False,
            ext_hook=no_ext,
            list_hook=count,
            object_hook=count,
            max_str_len=min(max_bytes, limits.max_str_len),
            max_bin_len=min(max_bytes, limits.max_array_bytes),
            max_array_len=per_container,
            max_map_len=per_container,
            max_ext_len=0,
        )
    except MessageError:
        raise
    except _TooManyItems:
        raise LimitError(
            f"{caps.name}: more than {caps.max_items} list and map entries in one message"
        ) from None
    except ValueError as exc:
        if "max_ext_len" in str(exc):
            raise DecodeError("msgpack ext types are not allowed") from exc
        if "exceeds max_" in str(exc):
            raise LimitError(f"{caps.name}: message too large: {exc}") from exc
        raise DecodeError(f"not a msgpack message: {exc}") from exc
    except (TypeError, msgpack.UnpackException, RecursionError) as exc:
        raise DecodeError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc


def _expected_caps(
    expected: type | tuple[type, ...] | None, registry: Mapping[tuple[str, int], type]
) -> Caps:
    if expected is None:
        return _caps_of_any(tuple(registry.values()), "message")
    if isinstance(expected, tuple):
        return _caps_of_any(expected, " or ".join(c.__name__ for c in expected))
    return caps_of(expected)


def check_size(
    n_bytes: int, expected: type | tuple[type, ...], limits: Limits = DEFAULT_LIMITS
) -> None:
    """LimitError when ``n_bytes`` is more than :func:`decode` accepts for ``expected``: for a
    receiver that can tell the size before it copies the bytes out of its transport."""
    caps = _expected_caps(expected, {})
    max_bytes = min(caps.max_bytes, limits.max_message_bytes)
    if n_bytes > max_bytes:
        raise LimitError(
            f"{caps.name}: message of {n_bytes} bytes exceeds its limit of {max_bytes} bytes"
        )


def decode(
    data: bytes | bytearray | memoryview,
    expected: type[T] | tuple[type, ...] | None = None,
    *,
    registry: Mapping[tuple[str, int], type] | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> T:
    """Decode bytes into a message.

    ``expected``: the message class (or classes) the caller accepts; anything else is a
    SchemaError. Their caps (``MAX_BYTES``, ``MAX_ITEMS``) bound what is unpacked: bytes over
    them are a LimitError before any unpacking. None accepts any class of ``registry``, within
    the widest caps of them all (for tools and tests; what comes from the network names its
    class); the message's own class's caps are checked once its type is read.
    ``registry`` maps (type, version) to classes; by default :data:`bus.messages.REGISTRY`.
    Raises a :class:`MessageError` subclass on any problem; never anything else.
    """
    if registry is None:
        from bus.messages import REGISTRY as registry
    assert registry is not None  # for mypy: the import above does not narrow it
    caps = _expected_caps(expected, registry)
    envelope = _unpack(data, caps, limits)
    if not isinstance(envelope, dict) or set(envelope) != {"v", "type", "body"}:
        raise DecodeError("not an autoil envelope {v, type, body}")
    type_name, version = envelope["type"], envelope["v"]
    if not isinstance(type_name, str) or not isinstance(version, int) or isinstance(version, bool):
        raise DecodeError("envelope type must be a string and v an integer")
    cls = registry.get((type_name, version))
    if cls is None:
        known = sorted(v for (t, v) in registry if t == type_name)
        if known:
            raise SchemaError(f"{type_name} schema version {version} unknown (known: {known})")
        raise SchemaError(f"unknown message type {type_name[:60]!r}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            names = ", ".join(c.__name__ for c in allowed)
            raise SchemaError(f"expected {names}, got {type_name}")
    own = caps_of(cls)
    if own.max_bytes < caps.max_bytes and len(data) > own.max_bytes:
        raise LimitError(
            f"{type_name}: message of {len(data)} bytes exceeds {type_name}.MAX_BYTES = "
            f"{own.max_bytes}"
        )
    try:
        return cast(T, _decode_fields(envelope["body"], schema_of(cls), type_name, limits))
    except RecursionError as exc:
        raise DecodeError(f"{type_name}: nested too deeply") from exc
