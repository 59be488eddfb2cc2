"""The MCAP ``episode`` metadata record: :class:`EpisodeMeta` <-> a ``dict[str, str]``.

MCAP metadata values are strings. Each EpisodeMeta field is stringified by its type:

- ``str`` fields (ids, ``source``, ``config_hash``): as is;
- ``int`` fields (``n_steps``, ``round``, ``*_unix_ns``): decimal (``"12"``);
- ``int | None`` (``seed``): decimal, or ``"none"``;
- ``bool | None`` (``env_success``): ``"true"``, ``"false"`` or ``"unknown"``;
- ``float`` (``control_hz``, ``operator_s``): Python ``repr`` (shortest round-trip form);
- ``extra``: compact JSON object with sorted keys.

Plus ``format_version`` (``"1"``) and ``meta_schema`` (EpisodeMeta's SCHEMA). Keys a reader does
not know are ignored (additions are backward compatible); a missing required field or a value that
does not parse is an error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

from bus.errors import ValidationError
from bus.messages import EpisodeMeta

FORMAT_VERSION = "1"
RECORD_NAME = "episode"


def _kind(tp: Any) -> str:
    """One of ``str int int? bool? float map`` for an EpisodeMeta field type."""
    origin = typing.get_origin(tp)
    args = set(typing.get_args(tp))
    if tp is str or origin is typing.Literal:
        return "str"
    if tp is int:
        return "int"
    if tp is float:
        return "float"
    if args == {int, type(None)}:
        return "int?"
    if args == {bool, type(None)}:
        return "bool?"
    if origin is not None and "Mapping" in str(origin):
        return "map"
    raise TypeError(f"EpisodeMeta field type {tp!r} has no metadata encoding")  # a code bug


def _field_kinds() -> dict[str, str]:
    hints = typing.get_type_hints(EpisodeMeta)
    return {f.name: _kind(hints[f.name]) for f in dataclasses.fields(EpisodeMeta)}


def _to_str(value: Any, kind: str) -> str:
    if kind == "str":
        return str(value)
    if kind in ("int", "int?"):
        return "none" if value is None else str(int(value))
    if kind == "bool?":
        return "unknown" if value is None else ("true" if value else "false")
    if kind == "float":
        return repr(float(value))
    return json.dumps(dict(value), sort_keys=True, separators=(",", ":"))


def _from_str(text: str, kind: str, name: str) -> Any:
    if kind == "str":
        return text
    if kind == "int?" and text == "none":
        return None
    if kind in ("int", "int?"):
        if not text.lstrip("-").isdigit():
            raise ValidationError(f"metadata {name}={text[:40]!r} is not a decimal integer")
        return int(text)
    if kind == "bool?":
        table = {"true": True, "false": False, "unknown": None}
        if text not in table:
            raise ValidationError(f"metadata {name}={text[:40]!r} is not true/false/unknown")
        return table[text]
    if kind == "float":
        try:
            value = float(text)
        except ValueError:
            raise ValidationError(f"metadata {name}={text[:40]!r} is not a number") from None
        if not math.isfinite(value):
            raise ValidationError(f"metadata {name} is not finite")
        return value
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        raise ValidationError(f"metadata {name} is not JSON") from None
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise ValidationError(f"metadata {name} must be a JSON object of strings")
    return data


def meta_to_record(meta: EpisodeMeta) -> dict[str, str]:
    """The ``episode`` metadata record of ``meta`` (every field, plus format_version)."""
    record = {name: _to_str(getattr(meta, name), kind) for name, kind in _field_kinds().items()}
    record["format_version"] = FORMAT_VERSION
    record["meta_schema"] = str(EpisodeMeta.SCHEMA)
    return record


def meta_from_record(record: dict[str, str]) -> EpisodeMeta:
    """Parse an ``episode`` record; raises ValidationError (a MessageError) when it is wrong."""
    version = record.get("format_version")
    if version != FORMAT_VERSION:
        raise ValidationError(f"episode format_version {version!r} unknown (known: '1')")
    kwargs: dict[str, Any] = {}
    required = {
        f.name
        for f in dataclasses.fields(EpisodeMeta)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    for name, kind in _field_kinds().items():
        if name in record:
            kwargs[name] = _from_str(record[name], kind, name)
        elif name in required:
            raise ValidationError(f"episode metadata lacks {name!r}")
    try:
        return EpisodeMeta(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ValidationError):
            raise
        raise ValidationError(f"episode metadata: {exc}") from exc


def episode_action_space(extra: Any) -> str:
    """The action space (``delta`` / ``absolute``, actors.sim.action_space) an episode's
    ``meta.extra`` records in its cell config; absent, as in episodes of other sources or older
    ones: ``delta``. ValueError for an unknown one."""
    from bus.messages.policy import check_action_space

    text = (extra or {}).get("cell_config")
    space = json.loads(text).get("action_space", "delta") if text else "delta"
    return check_action_space(str(space))
