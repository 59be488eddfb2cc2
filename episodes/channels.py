"""One MCAP channel of an episode file -> its (n, ...) array, every hostile shape, size and
payload refused in words (``EpisodeFileError``): the reader's per-channel decoding."""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np

from bus import codec
from episodes.errors import EpisodeFileError


def stack_channel(
    topic: str, channel_meta: dict[str, str], datas: list[bytes], n: int
) -> np.ndarray[Any, Any]:
    """One channel's messages -> an (n, ...) array (one np.frombuffer over joined payloads)."""
    dtype_s = channel_meta.get("dtype", "")
    if dtype_s not in codec.ALLOWED_DTYPES:
        raise EpisodeFileError(f"{topic}: dtype {dtype_s!r} not allowed")
    shape = json.loads(channel_meta.get("shape", "null"))
    limits, itemsize = codec.DEFAULT_LIMITS, np.dtype(dtype_s).itemsize
    dims_ok = (
        isinstance(shape, list)
        and len(shape) < limits.max_array_ndim
        and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    )
    if not dims_ok:
        raise EpisodeFileError(f"{topic}: bad per-step shape {shape!r}")
    if max(shape, default=1) * itemsize > limits.max_array_bytes:
        raise EpisodeFileError(
            f"{topic}: per-step shape {shape} exceeds the array limit "
            f"of {limits.max_array_bytes} bytes"
        )
    if len(datas) != n:
        raise EpisodeFileError(f"{topic}: {len(datas)} messages for {n} steps")
    step_bytes = math.prod(shape) * itemsize
    raws = []
    for data in datas:
        try:
            msg = msgpack.unpackb(
                data,
                raw=False,
                max_bin_len=step_bytes,
                max_array_len=limits.max_array_ndim,
                max_map_len=0,
                max_str_len=16,
                max_ext_len=0,
            )
        except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:
            raise EpisodeFileError(
                f"{topic}: a message is no [dtype, shape, bytes] of the "
                f"channel's {step_bytes} bytes per step ({exc})"
            ) from exc
        if not (isinstance(msg, list) and len(msg) == 3 and isinstance(msg[2], bytes)):
            raise EpisodeFileError(f"{topic}: a message is not [dtype, shape, bytes]")
        d, s, raw = msg
        if d != dtype_s or s != shape or len(raw) != step_bytes:
            raise EpisodeFileError(
                f"{topic}: a message has {d}{s} ({len(raw)} bytes), the channel says "
                f"{dtype_s}{shape} ({step_bytes} bytes)"
            )
        raws.append(raw)
    flat = np.frombuffer(b"".join(raws), dtype=np.dtype(dtype_s))
    return flat.reshape([n, *shape])
