"""Configuration: frozen dataclasses filled from code defaults, then a TOML table, then overrides.

Every service has one frozen config dataclass (a docstring per field) and shares
:class:`BusConfig`. :func:`load` resolves the layers; an unknown key anywhere is a
:class:`bus.errors.ConfigError` naming the key and the keys that are known. Configs are plain data:
nothing in a file can execute code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, cast

from bus.errors import ConfigError

C = TypeVar("C")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for loopback endpoints)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return cast(int, s.getsockname()[1])


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the Zenoh bus (the same flags on every ``autoil`` subcommand)."""

    mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh session mode: ``peer`` (default), ``client`` (needs a router) or ``router``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/10.0.0.5:7447``. With neither ``connect`` nor
    ``listen`` set, a peer or client connects to ``tcp/127.0.0.1:7447`` (``autoil router``)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``."""
    zenoh_config: str = ""
    """Optional Zenoh JSON5 configuration file, applied first (TLS, auth, ACL...)."""
    fleet: str = "default"
    """Fleet name: every key lives under ``autoil/{fleet}/``."""
    multicast_scouting: bool = False
    """Find peers by UDP multicast (off: fleets name their endpoints)."""
    lease_ms: int = 10_000
    """Zenoh transport lease: how soon a silent (e.g. SIGSTOPped) peer is dropped."""
    heartbeat_interval_s: float = 1.0
    """Period of the application heartbeat every process publishes."""
    query_timeout_s: float = 10.0
    """Default timeout of a query, seconds."""
    verify_repliers: bool | Literal["auto"] = "auto"
    """Accept a reply only from a session of the role that serves its key (the store's ingest
    and episode replies, the learner's training answers ...; ``bus.keys.replier_role``): the
    replier's Zenoh id must be one that answers the role's heartbeat queryable, which on a secure
    fleet only that role's credential may declare. "auto": on when the Zenoh config authenticates
    (a user/password or TLS); true: always; false: never (design notes, "Authenticated
    replies")."""

    def __post_init__(self) -> None:
        from bus.errors import InvalidId
        from bus.keys import check_id  # late import: keys imports errors only

        try:
            check_id(self.fleet, "fleet")
        except InvalidId as exc:
            raise ConfigError(f"bus.fleet: {exc}") from exc
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"bus.mode must be peer, client or router, got {self.mode!r}")
        if not 0.01 <= self.heartbeat_interval_s <= 600:
            raise ConfigError("bus.heartbeat_interval_s must lie in [0.01, 600]")
        if not 0 < self.query_timeout_s <= 3600:
            raise ConfigError("bus.query_timeout_s must lie in (0, 3600]")
        for endpoint in self.connect + self.listen:
            if not isinstance(endpoint, str) or "/" not in endpoint:
                raise ConfigError(f"bus endpoint {endpoint!r} must look like tcp/HOST:PORT")

    def endpoints(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(connect, listen) with the default applied."""
        if not self.connect and not self.listen and not self.zenoh_config:
            if self.mode == "router":
                return (), (DEFAULT_ENDPOINT,)
            return (DEFAULT_ENDPOINT,), ()
        return self.connect, self.listen


def _type_label(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check a TOML value against a field type; lists become tuples, tables dataclasses."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} is not a {_type_label(tp)}")
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table")
        return build(cast(type, tp), value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping, typing.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table")
        _, val_t = typing.get_args(tp) or (str, Any)
        return types.MappingProxyType(
            {str(k): _coerce(v, val_t, f"{where}.{k}") for k, v in value.items()}
        )
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool):
        if type(value) is not tp:
            raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {_type_label(tp)}")


def build(cls: type[C], values: Mapping[str, Any], where: str = "") -> C:
    """An instance of ``cls`` from defaults overlaid with ``values``; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cast(Any, cls)) if f.init]
    unknown = sorted(set(values) - set(names))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]!r} for {cls.__name__} "
            f"(known keys: {', '.join(names)})"
        )
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc


def read_toml(path: str | Path) -> dict[str, Any]:
    """The TOML file as a dict; ConfigError with the file name when it cannot be read."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {p} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=VALUE`` -> (["a", "b"], value); VALUE is TOML (``3``, ``true``, ``"x"``, ``[1]``)
    and falls back to a bare string."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    dotted, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return [p for p in dotted.strip().split(".") if p], value


def merge(base: Mapping[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``base`` (nested dicts from TOML) with ``section.key=value`` overrides applied."""
    out: dict[str, Any] = json.loads(json.dumps(base))  # deep copy of plain TOML data
    for text in overrides:
        path, value = parse_override(text)
        set_path(out, path, value, f"override {text!r}")
    return out


def set_path(data: dict[str, Any], path: list[str], value: Any, what: str) -> None:
    """``data[p0][p1]... = value``, making tables on the way; ConfigError (starting with
    ``what``) where a part is not a table."""
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{what}: {part} is not a table")
    node[path[-1]] = value


def load(cls: type[C], data: Mapping[str, Any], section: str | None = None) -> C:
    """``cls`` from the table ``section`` of ``data`` (the whole of it when None)."""
    table = data.get(section, {}) if section else data
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{section}] must be a table")
    return build(cls, table, section or "")


def to_plain(cfg: Any) -> Any:
    """A JSON-ready form of a config dataclass (for writing next to artifacts)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [to_plain(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {k: to_plain(v) for k, v in cfg.items()}
    return cfg


def config_hash(cfg: Any) -> str:
    """Short stable hash of a resolved config (recorded in episodes and checkpoints)."""
    blob = json.dumps(to_plain(cfg), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
