"""Value checks used by the message dataclasses' ``__post_init__`` (raise ValidationError)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from bus.errors import ValidationError
from bus.keys import check_id


def finite_float(value: float, what: str, lo: float = -math.inf, hi: float = math.inf) -> None:
    """``value`` is a finite number in [lo, hi]."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValidationError(f"{what} must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise ValidationError(f"{what} must lie in [{lo}, {hi}], got {value}")


def non_negative_int(value: int, what: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValidationError(f"{what} must be a non-negative int, got {value!r}")


def array(
    arr: np.ndarray[Any, Any],
    what: str,
    *,
    ndim: int | None = None,
    kinds: str = "biuf",
    finite: bool = False,
) -> None:
    """``arr`` is an ndarray of dtype kind in ``kinds`` ('b' bool, 'i'/'u' int, 'f' float)."""
    if not isinstance(arr, np.ndarray):
        raise ValidationError(f"{what} must be a numpy array, got {type(arr).__name__}")
    if arr.dtype.kind not in kinds:
        raise ValidationError(f"{what} has dtype {arr.dtype}, expected kind in {kinds!r}")
    if ndim is not None and arr.ndim != ndim:
        raise ValidationError(f"{what} must have {ndim} dimensions, got shape {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValidationError(f"{what} holds NaN or inf")


INT64_MAX = 2**63 - 1


def times_ns(arr: np.ndarray[Any, Any], what: str, *, increasing: bool = False) -> None:
    """``arr`` is a 1-D int array of times in [0, 2**63) ns (an int64 clock; a uint64 array may
    hold values past it); ``increasing``: each strictly after the one before. Compared as
    values, never by difference: ``np.diff`` of a uint64 array wraps a decrease around to a huge
    increase."""
    array(arr, what, ndim=1, kinds="iu")
    if not arr.size:
        return
    if int(arr.min()) < 0 or int(arr.max()) > INT64_MAX:
        raise ValidationError(f"{what} must lie in [0, 2**63) ns")
    if increasing and not bool(np.all(arr[1:] > arr[:-1])):
        raise ValidationError(f"{what} must increase strictly")


def time_ns(value: int, what: str) -> None:
    """``value`` is an int time in [0, 2**63) ns."""
    non_negative_int(value, what)
    if value > INT64_MAX:
        raise ValidationError(f"{what} must be below 2**63 ns, got {value}")


def ids(values: Iterable[str], what: str) -> None:
    for v in values:
        check_id(v, what)


def str_map(values: Mapping[str, str], what: str, max_len: int = 4096) -> None:
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, str) or len(v) > max_len:
            raise ValidationError(f"{what} must map str to str (values <= {max_len} chars)")


def float_map(values: Mapping[str, float], what: str) -> None:
    for k, v in values.items():
        if not isinstance(k, str):
            raise ValidationError(f"{what} keys must be strings")
        finite_float(v, f"{what}[{k!r}]")


def one_of(value: str, allowed: Iterable[str], what: str) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValidationError(f"{what} must be one of {allowed}, got {value!r}")
