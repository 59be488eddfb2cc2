"""The store's client calls for actors, the learner, tools and tests (all over ``Bus.query``).

It lives in the shared ``episodes`` package (not in ``replay_store``) so that services can use it
without importing the store service: it needs only the wire contract and the episode format.

Every function blocks until the store answered (``timeout_s`` per query, default the bus's).
Errors: ``bus.errors.BusTimeout`` (no store answered), ``bus.session.RemoteError`` (the store
refused; ``.code`` says why, ``busy``/``io`` are transient), ``bus.errors.MessageError``
(a reply or blob that does not verify).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from typing import Any

from bus.blobs import DEFAULT_CHUNK_BYTES, fetch_blob, put_blob
from bus.errors import BusTimeout
from bus.messages import (
    EpisodeChunk,
    EpisodeList,
    EpisodeQuery,
    EpisodeRow,
    IngestAck,
    Ok,
)
from bus.session import Bus
from episodes.chunks import split_episode
from episodes.format import Episode, episode_from_bytes


def wait_for_store(bus: Bus, timeout_s: float = 10.0) -> None:
    """Block until a store answers a list query; BusTimeout after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            bus.query(bus.keys.store_episodes("list"), EpisodeQuery(limit=1), EpisodeList, 0.5)
            return
        except BusTimeout:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def list_episodes(
    bus: Bus,
    query: EpisodeQuery | None = None,
    *,
    max_rows: int | None = None,
    timeout_s: float | None = None,
) -> list[EpisodeRow]:
    """Every row matching ``query`` from ``query.offset`` (and its cursor) on, paged by
    ``query.limit`` rows: each page after the first starts after the last row read (the keyset
    cursor of ``EpisodeQuery``), so rows that leave the set while it pages (e.g. the untagged
    episodes being tagged) make it skip none of the others."""
    q = query or EpisodeQuery()
    rows: list[EpisodeRow] = []
    while max_rows is None or len(rows) < max_rows:
        page = bus.query(bus.keys.store_episodes("list"), q, EpisodeList, timeout_s)
        rows.extend(page.rows)
        if not page.rows or q.offset + len(page.rows) >= page.total:
            break
        q = after(q, page.rows[-1])
    return rows if max_rows is None else rows[:max_rows]


def after(query: EpisodeQuery, row: EpisodeRow) -> EpisodeQuery:
    """``query``'s next page: the rows after ``row`` (its cursor; no offset)."""
    return replace(
        query, offset=0, after_unix_ns=row.committed_unix_ns, after_episode_id=row.episode_id
    )


def fetch_episode_bytes(
    bus: Bus,
    episode_id: str,
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    timeout_s: float | None = None,
) -> bytes:
    """The committed episode's MCAP file, verified against its sha256."""
    return fetch_blob(
        bus,
        bus.keys.store_episodes("read"),
        episode_id,
        chunk_bytes=chunk_bytes,
        timeout_s=timeout_s,
    )


def fetch_episode(
    bus: Bus,
    episode_id: str,
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    timeout_s: float | None = None,
) -> Episode:
    """The committed episode, fetched in chunks, sha256-verified and parsed."""
    data = fetch_episode_bytes(bus, episode_id, chunk_bytes=chunk_bytes, timeout_s=timeout_s)
    return episode_from_bytes(data, episode_id)


def put_checkpoint(
    bus: Bus,
    name: str,
    data: bytes,
    sidecar_json: str,
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    timeout_s: float | None = None,
) -> Ok:
    """Upload checkpoint ``name`` (``<policy>.<version>``): safetensors bytes + JSON sidecar.

    Returns the final ``Ok`` (detail ``stored`` or ``exists``). Resumable: re-uploading sends
    chunks the store already has as ``duplicate``.
    """
    return put_blob(
        bus,
        bus.keys.store_checkpoints("put"),
        name,
        data,
        sidecar_json,
        chunk_bytes=chunk_bytes,
        timeout_s=timeout_s,
    )


def get_checkpoint(
    bus: Bus, name: str, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES, timeout_s: float | None = None
) -> bytes:
    """The checkpoint blob ``<policy>.<version>``, verified against its sha256."""
    return fetch_blob(
        bus, bus.keys.store_checkpoints("get"), name, chunk_bytes=chunk_bytes, timeout_s=timeout_s
    )


def list_checkpoints(bus: Bus, timeout_s: float | None = None) -> list[dict[str, Any]]:
    """[{policy, version, sha256, size_bytes, created_unix_ns}] of every stored checkpoint."""
    reply = bus.query(bus.keys.store_checkpoints("list"), None, Ok, timeout_s)
    return list(json.loads(reply.detail))


def episode_chunks(episode: Episode, steps_per_chunk: int = 100) -> list[EpisodeChunk]:
    """Split an episode into chunks 0..final of at most ``steps_per_chunk`` steps (>= 1 chunk)."""
    return split_episode(episode.meta, episode.steps, episode.initial_state, steps_per_chunk)


def send_chunk(
    bus: Bus, chunk: EpisodeChunk, timeout_s: float | None = None, *, cell: str | None = None
) -> IngestAck:
    """Send one chunk of ``cell``'s episode (default: the final chunk's ``meta.cell``; a
    non-final chunk carries no metadata, so it needs ``cell``); the store's ack (raises
    BusTimeout / RemoteError, e.g. ``busy``)."""
    if cell is None:
        if chunk.meta is None:
            raise ValueError(f"send_chunk: chunk {chunk.seq} of {chunk.episode_id} needs cell=")
        cell = chunk.meta.cell
    key = bus.keys.ingest(cell, chunk.episode_id, chunk.seq)
    return bus.query(key, chunk, IngestAck, timeout_s)


def send_episode(
    bus: Bus, episode: Episode, *, steps_per_chunk: int = 100, timeout_s: float | None = None
) -> IngestAck:
    """Send every chunk, then any the store reports ``missing``; returns the last ack.

    The ack is ``committed`` on success, or ``rejected``. Transport errors propagate: the caller
    retries the whole episode (ingest is idempotent).
    """
    chunks = episode_chunks(episode, steps_per_chunk)
    ack = None
    for chunk in chunks:
        ack = send_chunk(bus, chunk, timeout_s, cell=episode.meta.cell)
        if ack.status in ("committed", "rejected"):
            return ack
    for _ in range(3):
        if ack is None or ack.status != "incomplete":
            break
        for seq in (*ack.missing, chunks[-1].seq):
            ack = send_chunk(bus, chunks[seq], timeout_s, cell=episode.meta.cell)
            if ack.status in ("committed", "rejected"):
                return ack
    assert ack is not None
    return ack
