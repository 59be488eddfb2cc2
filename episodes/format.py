"""Episode files: one MCAP file per episode (see ``docs/episode-format.md``).

Layout: one channel per observation key (``/obs/<key>``), ``/action``, ``/state`` and ``/reward``
when present; message encoding ``msgpack``, one message per step holding that step's array as
``[dtype, shape, bytes]``; log_time = publish_time = the step's monotonic ``t_ns``, sequence =
step index; zstd chunks; the initial state as the attachment ``initial_state`` (bytes of
``bus.codec.encode(InitialState)``); the metadata record ``episode`` (see
:mod:`episodes.meta_record`). Other channels (e.g. ``/events``) are ignored by the reader.

Writing is atomic (``.partial`` -> fsync -> rename -> fsync dir). Reading uses the official
``mcap`` reader and batches each channel into one array; every problem with a file raises
:class:`EpisodeFileError`, never anything else.
"""

from __future__ import annotations

import io
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

import msgpack
import numpy as np
from mcap.opcode import Opcode
from mcap.reader import McapReader, make_reader
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from bus import codec
from bus.errors import ValidationError
from bus.messages import EpisodeMeta, InitialState, StepBlock
from episodes.blocks import _check_same, concat_blocks
from episodes.channels import stack_channel
from episodes.errors import EpisodeFileError
from episodes.meta_record import FORMAT_VERSION, RECORD_NAME, meta_from_record, meta_to_record

__all__ = [
    "FORMAT_VERSION",
    "Episode",
    "EpisodeFileError",
    "EpisodeWriter",
    "concat_blocks",
    "episode_bytes",
    "episode_from_bytes",
    "read_episode",
    "read_meta",
    "write_bytes_atomic",
    "write_episode",
]

ENCODING = "msgpack"
PROFILE = "autoil"
INITIAL_STATE = "initial_state"
INITIAL_STATE_MEDIA = "application/vnd.autoil.initial-state+msgpack"
CHUNK_BYTES = 4 * 2**20
_FAST_MCAP = True
"""Write messages straight into mcap's chunk builder (see _add_messages); False: add_message."""
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


@dataclass(frozen=True)
class Episode:
    """One whole episode: metadata, all steps (n = meta.n_steps) and the initial state."""

    meta: EpisodeMeta
    steps: StepBlock
    initial_state: InitialState | None = None


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def _channels(steps: StepBlock) -> list[tuple[str, np.ndarray[Any, Any]]]:
    out = [(f"/obs/{k}", v) for k, v in sorted(steps.obs.items())]
    out.append(("/action", steps.actions))
    if steps.states is not None:
        out.append(("/state", steps.states))
    if steps.rewards is not None:
        out.append(("/reward", steps.rewards))
    return out


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, times
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _series(
    topic: str, arr: np.ndarray[Any, Any]
) -> tuple[str, str, list[int], np.ndarray[Any, Any]]:
    arr = np.ascontiguousarray(arr)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    dtype, shape = arr.dtype.str, list(arr.shape[1:])
    if dtype not in codec.ALLOWED_DTYPES:
        raise ValidationError(f"{topic}: dtype {arr.dtype} is not allowed")
    return topic, dtype, shape, arr


class EpisodeWriter:
    """Builds one episode's MCAP file in memory, step block by step block.

    ``add_block`` encodes a block's steps as they come (the store feeds chunks in seq order);
    ``finish(meta, initial_state)`` checks ``meta.n_steps`` and returns the file's bytes, which
    equal ``episode_bytes`` of the concatenated episode. Every block must match the first one's
    observation keys, dtypes and per-step shapes (ValidationError otherwise, as concat_blocks).
    Not thread-safe; one writer per episode.
    """

    def __init__(self, compression: str = "zstd"):
        if compression not in _COMPRESSION:
            raise ValidationError(f"compression must be one of {sorted(_COMPRESSION)}")
        self._buf = io.BytesIO()
        self._writer = Writer(
            self._buf, chunk_size=CHUNK_BYTES, compression=_COMPRESSION[compression]
        )
        self._first: StepBlock | None = None
        self._cids: list[int] = []
        self._blocks = 0
        self.n_steps = 0

    def _start(self, steps: StepBlock) -> None:
        self._writer.start(profile=PROFILE, library=f"autoil-episodes/{FORMAT_VERSION}")
        for topic, dtype, shape, _arr in (_series(t, a) for t, a in _channels(steps)):
            meta = {"dtype": dtype, "shape": json.dumps(shape)}
            self._cids.append(self._writer.register_channel(topic, ENCODING, 0, meta))
        self._first = steps

    def add_block(self, steps: StepBlock) -> None:
        """Append ``steps`` (n >= 0 steps) to the episode. Raises ValidationError."""
        if self._first is not None:
            try:
                _check_same([self._first, steps])
            except ValidationError as exc:
                raise ValidationError(f"block {self._blocks}: {exc}") from exc
        t_ns = steps.t_ns.astype(np.int64)
        if t_ns.size and int(t_ns.min()) < 0:
            raise ValidationError("t_ns must be non-negative (MCAP log times are unsigned)")
        series = [_series(t, a) for t, a in _channels(steps)]
        if self._first is None:
            self._start(steps)
        rows = []
        for cid, (_topic, dtype, shape, arr) in zip(self._cids, series):
            step_bytes = arr[:1].nbytes if arr.shape[0] else 0
            head = msgpack.packb([dtype, shape, bytes(step_bytes)], use_bin_type=True)
            rows.append((cid, head[: len(head) - step_bytes], step_bytes, arr))
        _add_messages(self._writer, t_ns.tolist(), self.n_steps, rows)
        self.n_steps += steps.n_steps
        self._blocks += 1

    def finish(self, meta: EpisodeMeta, initial_state: InitialState | None) -> bytes:
        """The whole file. Raises ValidationError when ``meta.n_steps`` differs from the steps."""
        if self._first is None:
            raise ValidationError("no step block was added")
        if self.n_steps != meta.n_steps:
            raise ValidationError(f"meta.n_steps={meta.n_steps} but the steps hold {self.n_steps}")
        writer = self._writer
        if initial_state is not None:
            t0 = max(meta.started_unix_ns, 0)
            blob = codec.encode(initial_state)
            writer.add_attachment(t0, t0, INITIAL_STATE, INITIAL_STATE_MEDIA, blob)
        writer.add_metadata(RECORD_NAME, meta_to_record(meta))
        writer.finish()
        return self._buf.getvalue()


def _add_messages(
    writer: Writer,
    times: list[int],
    seq0: int,
    rows: list[tuple[int, bytes, int, np.ndarray[Any, Any]]],
) -> None:
    """One message per step and channel, in step order: ``Writer.add_message``'s exact effect.

    ``rows``: (channel id, msgpack head of [dtype, shape, bin], bytes per step, (n, ...) array).
    mcap 1.6's per-message path costs ~20 us in Python; this writes the same records into the
    writer's chunk builder directly (same bytes, same chunk boundaries, indexes and statistics).
    Where the writer's internals differ (another mcap version), it falls back to add_message.
    """
    # numpy's stubs give ndarray __buffer__ only on Python >= 3.12; it is a buffer on 3.11
    flats = [
        (cid, head, size, memoryview(arr.reshape(-1).view(np.uint8)))  # type: ignore[arg-type]
        for cid, head, size, arr in rows
    ]
    try:
        # the writer's name-mangled internals: Any to mypy (cast does nothing at run time)
        stats = cast(Any, writer)._Writer__statistics
        builder = cast(Any, writer)._Writer__chunk_builder
        limit = cast(Any, writer)._Writer__chunk_size
        finalize = cast(Any, writer)._Writer__finalize_chunk
        builder.record_writer._buffer.tell  # noqa: B018
        fast = _FAST_MCAP and builder is not None
    except AttributeError:
        fast = False
    if not fast:
        for i, t in enumerate(times):
            for cid, head, size, flat in flats:
                data = head + flat[i * size : (i + 1) * size].tobytes()
                writer.add_message(cid, log_time=t, data=data, publish_time=t, sequence=seq0 + i)
        return
    if not times:
        return
    pack, fixed, msg_op = _MESSAGE_HEAD.pack, _MESSAGE_FIXED, int(Opcode.MESSAGE)
    buf = builder.record_writer._buffer
    indices = builder.message_indices
    for i, t in enumerate(times):
        seq = seq0 + i
        for cid, head, size, flat in flats:
            if builder.num_messages == 0:
                builder.message_start_time = t
            elif t < builder.message_start_time:
                builder.message_start_time = t
            if t > builder.message_end_time:
                builder.message_end_time = t
            index = indices.get(cid)
            if not index:
                index = indices[cid] = MessageIndex(channel_id=cid, records=[])
            offset = buf.tell()
            index.records.append((t, offset))
            builder.num_messages += 1
            buf.write(pack(msg_op, fixed + len(head) + size, cid, seq, t, t))
            buf.write(head)
            buf.write(flat[i * size : (i + 1) * size])
            if offset + 9 + fixed + len(head) + size > limit:
                finalize()
                buf = builder.record_writer._buffer
    counts = stats.channel_message_counts
    for cid, *_rest in flats:
        counts[cid] += len(times)
    lo, hi = min(times), max(times)
    stats.message_start_time = lo if stats.message_count == 0 else min(lo, stats.message_start_time)
    stats.message_end_time = max(hi, stats.message_end_time)
    stats.message_count += len(times) * len(flats)


def _write_mcap(stream: IO[bytes], episode: Episode, compression: str) -> None:
    meta, steps = episode.meta, episode.steps
    if steps.n_steps != meta.n_steps:
        raise ValidationError(f"meta.n_steps={meta.n_steps} but the steps hold {steps.n_steps}")
    writer = EpisodeWriter(compression)
    writer.add_block(steps)
    stream.write(writer.finish(meta, episode.initial_state))


def episode_bytes(episode: Episode, *, compression: str = "zstd") -> bytes:
    """The whole MCAP file of ``episode`` in memory (deterministic for equal episodes)."""
    buf = io.BytesIO()
    _write_mcap(buf, episode, compression)
    return buf.getvalue()


def fsync_dir(path: Path) -> None:
    """fsync the directory ``path``: the names created in it are durable after this."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(path: Path, data: bytes) -> int:
    """Write ``data`` to ``path`` atomically: ``path.partial``, fsync, rename, fsync the dir.

    Creates parent directories. A crash leaves either the old file, no file, or a ``.partial``
    that is never read as an episode. Returns the number of bytes written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.rename(partial, path)
    fsync_dir(path.parent)
    return len(data)


def write_episode(path: Path, episode: Episode, *, compression: str = "zstd") -> int:
    """Write ``episode`` to ``path`` atomically (see :func:`write_bytes_atomic`); bytes written.

    Raises ValidationError when the episode is inconsistent (n_steps, negative t_ns, dtype).
    """
    return write_bytes_atomic(Path(path), episode_bytes(episode, compression=compression))


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def _meta_of(reader: McapReader) -> EpisodeMeta:
    records = [m for m in reader.iter_metadata() if m.name == RECORD_NAME]
    if len(records) != 1:
        raise EpisodeFileError(f"expected one '{RECORD_NAME}' metadata record, got {len(records)}")
    return meta_from_record(dict(records[0].metadata))


def _steps_of(reader: McapReader, n: int) -> StepBlock:
    summary = reader.get_summary()
    if summary is None:
        raise EpisodeFileError("no summary section (file not finished)")
    channels = summary.channels
    datas: dict[int, list[bytes]] = {cid: [] for cid in channels}
    seqs: dict[int, list[int]] = {cid: [] for cid in channels}
    times: dict[int, list[int]] = {cid: [] for cid in channels}
    for _schema, channel, message in reader.iter_messages(log_time_order=False):
        datas[channel.id].append(message.data)
        seqs[channel.id].append(message.sequence)
        times[channel.id].append(message.log_time)
    by_topic = {}
    for cid, ch in channels.items():
        order = seqs[cid]
        if order != list(range(len(order))):  # written in step order; re-sort if a tool did not
            perm = np.argsort(np.asarray(order, dtype=np.int64), kind="stable")
            datas[cid] = [datas[cid][i] for i in perm]
            times[cid] = [times[cid][i] for i in perm]
        by_topic[ch.topic] = cid
    if "/action" not in by_topic:
        raise EpisodeFileError("no /action channel")

    def arr(topic: str) -> np.ndarray[Any, Any]:
        cid = by_topic[topic]
        return stack_channel(topic, dict(channels[cid].metadata), datas[cid], n)

    obs = {t[len("/obs/") :]: arr(t) for t in sorted(by_topic) if t.startswith("/obs/")}
    return StepBlock(
        t_ns=np.asarray(times[by_topic["/action"]], dtype=np.int64),
        actions=arr("/action"),
        obs=obs,
        states=arr("/state") if "/state" in by_topic else None,
        rewards=arr("/reward") if "/reward" in by_topic else None,
    )


def _initial_state_of(reader: McapReader) -> InitialState | None:
    found = [a for a in reader.iter_attachments() if a.name == INITIAL_STATE]
    if not found:
        return None
    if len(found) > 1:
        raise EpisodeFileError("more than one initial_state attachment")
    return codec.decode(bytes(found[0].data), InitialState)


def _read_stream(stream: IO[bytes], what: str, *, meta_only: bool = False) -> Episode | EpisodeMeta:
    try:
        reader = make_reader(stream, validate_crcs=True)
        meta = _meta_of(reader)
        if meta_only:
            return meta
        steps = _steps_of(reader, meta.n_steps)
        return Episode(meta=meta, steps=steps, initial_state=_initial_state_of(reader))
    except EpisodeFileError:
        raise
    except Exception as exc:  # the contract: anything wrong with a file is an EpisodeFileError
        raise EpisodeFileError(f"{what}: {type(exc).__name__}: {exc}"[:1000]) from exc


def read_episode(path: Path) -> Episode:
    """The whole episode in ``path``. Arrays are read-only views. Raises EpisodeFileError."""
    try:
        with open(path, "rb") as f:
            return _read_stream(f, str(path))  # type: ignore[return-value]
    except OSError as exc:
        raise EpisodeFileError(f"{path}: {exc}") from exc


def read_meta(path: Path) -> EpisodeMeta:
    """Only the ``episode`` metadata record (seeks via the summary; no message is decoded)."""
    try:
        with open(path, "rb") as f:
            return _read_stream(f, str(path), meta_only=True)  # type: ignore[return-value]
    except OSError as exc:
        raise EpisodeFileError(f"{path}: {exc}") from exc


def episode_from_bytes(data: bytes, what: str = "episode bytes") -> Episode:
    """Parse a whole MCAP file held in memory (e.g. fetched from the store)."""
    return _read_stream(io.BytesIO(data), what)  # type: ignore[return-value]
