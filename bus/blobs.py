"""Chunked blobs over the bus: episode files and checkpoints travel as ``BlobChunk`` s.

A reader asks ``BlobRead(name, offset, length)`` repeatedly and reassembles; every chunk names
the whole blob's size and sha256, which the reader verifies at the end (and the blob must not
change while it is read). A writer sends ``BlobPut`` chunks in order; the one that reaches
``total_bytes`` completes the blob. Chunking keeps each message small (STACK.md: one 50 MB put
is ~4x slower than 1 MB chunks) and bounds what a receiver must hold.
"""

from __future__ import annotations

import hashlib

from bus.errors import ValidationError
from bus.messages import BlobChunk, BlobPut, BlobRead, Ok
from bus.messages.store import MAX_BLOB_CHUNK
from bus.session import Bus

DEFAULT_CHUNK_BYTES = 4 * 2**20


def fetch_blob(
    bus: Bus,
    key: str,
    name: str,
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    timeout_s: float | None = None,
    expected_sha256: str | None = None,
) -> bytes:
    """The blob ``name`` from the queryable ``key``, sha256-verified.

    Raises ValidationError when the bytes do not match (or differ from ``expected_sha256``, e.g.
    the sha256 an announcement promised), BusTimeout / RemoteError from the queries.
    """
    step = min(chunk_bytes, MAX_BLOB_CHUNK)
    parts: list[bytes] = []
    offset, total, sha = 0, None, None
    while total is None or offset < total:
        chunk = bus.query(
            key, BlobRead(name=name, offset=offset, length=step), BlobChunk, timeout_s
        )
        if chunk.offset != offset or (
            total is not None and (chunk.total_bytes, chunk.sha256) != (total, sha)
        ):
            raise ValidationError(f"{name}: the blob changed while it was read")
        total, sha = chunk.total_bytes, chunk.sha256
        if not chunk.data and offset < total:
            raise ValidationError(f"{name}: empty chunk at {offset} of {total}")
        parts.append(chunk.data)
        offset += len(chunk.data)
    data = b"".join(parts)
    if len(data) != total or hashlib.sha256(data).hexdigest() != sha:
        raise ValidationError(f"{name}: {len(data)} bytes do not match sha256 {sha}")
    if expected_sha256 is not None and sha != expected_sha256:
        raise ValidationError(f"{name}: sha256 {sha} is not the expected {expected_sha256}")
    return data


def put_blob(
    bus: Bus,
    key: str,
    name: str,
    data: bytes,
    sidecar_json: str = "",
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    timeout_s: float | None = None,
) -> Ok:
    """Upload ``data`` as blob ``name`` in order; returns the last ``Ok`` (``stored``/``exists``).

    Resumable: chunks the receiver already has are acknowledged again.
    """
    sha = hashlib.sha256(data).hexdigest()
    step = min(chunk_bytes, MAX_BLOB_CHUNK)
    reply = Ok()
    for offset in range(0, max(len(data), 1), step):
        put = BlobPut(
            name=name,
            offset=offset,
            data=data[offset : offset + step],
            total_bytes=len(data),
            sha256=sha,
            sidecar_json=sidecar_json,
        )
        reply = bus.query(key, put, Ok, timeout_s)
        if reply.detail == "exists":
            break
    return reply
