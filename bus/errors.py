"""One typed error family for everything that crosses the bus.

Every decode or validation failure raises a subclass of :class:`MessageError`; services catch that
one class, log it with its ``code`` and count it, and keep running.
"""

from __future__ import annotations


class BusError(Exception):
    """Base of every error raised by :mod:`bus`."""


class MessageError(BusError, ValueError):
    """A message that cannot be accepted. ``code`` is a short stable label for counters."""

    code = "invalid"


class DecodeError(MessageError):
    """The bytes are not a well-formed msgpack envelope (truncated, garbage, wrong container)."""

    code = "decode"


class SchemaError(MessageError):
    """Well-formed bytes that do not match a known schema: unknown type or version, unknown,
    missing or wrongly typed field."""

    code = "schema"


class ValidationError(MessageError):
    """A message of the right schema whose values break its contract (shape, NaN, range)."""

    code = "validation"


class LimitError(MessageError):
    """A message, array, string or collection larger than the configured limits."""

    code = "limit"


class InvalidId(MessageError):
    """An id that could widen a key expression or escape a directory (``*``, ``/``, ``..``...)."""

    code = "id"


class KeyMismatch(MessageError):
    """A request on another key than the one its endpoint answers (a wildcard that includes it)."""

    code = "key_mismatch"


class ConfigError(BusError):
    """A configuration file or override that does not fit its dataclass (names the key)."""


class BusTimeout(BusError, TimeoutError):
    """A query got no reply within its timeout."""
