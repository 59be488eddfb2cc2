"""Episode ingest: idempotent chunks in memory until the final one commits the episode.

Contract (per chunk, keyed by ``(episode_id, seq)``; see ``bus.messages.IngestAck``):

- already committed episode: the chunk is compared with the committed file
  (:mod:`replay_store.resend`). The same data -> ``duplicate`` (``committed`` for the final
  chunk: an actor whose ack was lost sends the rest, then ends); different data (another episode
  under a used id) -> ``rejected`` with a reason starting ``conflict:`` (counted as ``conflict``);
  the committed episode stays as it is and the actor keeps its episode (spool ``rejected/``);
- key differs from the chunk's (episode_id, seq), chunk over ``max_chunk_bytes``, episode over
  ``max_episode_bytes``, same seq with different bytes, a second final seq, a seq past the final,
  steps that do not concatenate or do not add up to ``meta.n_steps`` -> ``rejected`` (counted);
- same seq and same bytes -> ``duplicate``; a new chunk -> ``stored``;
- once the final chunk and every seq 0..final are in: create any new directory durably (each
  fsynced in its parent, up to the root), write the file (``.partial``, fsync, rename, fsync
  the directory), index it, reply ``committed`` (to whichever chunk completed it), then announce it;
  chunks are MCAP-encoded as soon as they are next in seq order (``EpisodeWriter``), so the
  commit only finishes the file; the bytes equal ``episode_bytes`` of the whole episode. With
  ``encoders`` > 0 that encoding runs on encoder threads after the chunk's ``stored`` reply (a
  ``stored`` chunk is held in memory either way), so the next chunk travels and is decoded while
  the previous one is compressed; the commit waits for them, then encodes whatever is left;
- final chunk in but seqs missing -> ``incomplete`` with ``missing``;
- the key names the cell (``Keys.ingest(cell, episode_id, seq)``; per-cell router identities
  let a cell send only under its own cell): a final chunk whose ``meta.cell`` is not the key's
  cell, or a chunk whose key names another cell than the episode's earlier chunks ->
  ``rejected`` (counted as ``cell_id``); with ``store.cell_bound_ids`` on, also an id that does
  not begin with the key's cell and "-" (so no cell can take another's episode ids);
- memory full (``max_pending_episodes`` / ``max_pending_bytes``), the cell's own share full
  (``max_pending_episodes_per_cell`` / ``max_pending_bytes_per_cell``) or the cell over its
  request rate (``max_ingest_rate_per_cell``) -> ``StoreError("busy")``, i.e. an
  ``ErrorReply(code="busy")`` whose detail names the limit: transient, retry later; one cell
  that floods the store fills only its own share. A disk error -> ``StoreError("io")``.

Pending chunks live in memory only: the actor keeps its spool until ``committed``, so a store crash
loses nothing acknowledged. Thread-safe: one lock for the table, one per episode for its chunks
and one per episode for its writer (taken in that order, or the writer's alone).
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus import codec
from bus.errors import MessageError, ValidationError
from bus.keys import Keys
from bus.messages import EpisodeChunk, EpisodeCommitted, IngestAck
from episodes.format import EpisodeWriter, write_bytes_atomic
from replay_store.config import Layout, StoreConfig
from replay_store.durable import DurableDirs
from replay_store.errors import StoreError
from replay_store.index import Index
from replay_store.quotas import CellQuotas
from replay_store.resend import ResendCheck

log = logging.getLogger("autoil.store")


@dataclass
class _Pending:
    chunks: dict[int, EpisodeChunk] = field(default_factory=dict)
    """Every chunk received (kept for the duplicate check until the commit)."""
    writer: EpisodeWriter | None = None
    encoded: int = 0
    """Seqs 0..encoded-1 are in ``writer``."""
    enc_lock: threading.Lock = field(default_factory=threading.Lock)
    """Held while ``writer``, ``encoded`` or ``error`` change (encoder threads take only it)."""
    error: str = ""
    """Why the blocks do not assemble (reported when the final chunk completes the episode)."""
    data: bytes | None = None
    """The finished file (kept so that a commit retried after a disk error writes it again)."""
    final_seq: int | None = None
    cell: str = ""
    """The cell named by the key of the episode's first chunk (every later chunk's key and the
    final chunk's ``meta.cell`` must name the same one)."""
    nbytes: int = 0
    last_s: float = field(default_factory=time.monotonic)
    done: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


def _same_arrays(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def same_chunk(a: EpisodeChunk, b: EpisodeChunk) -> bool:
    """Whether two chunks hold the same data (the idempotency check; no hashing on the hot path)."""
    sa, sb = a.steps, b.steps
    if (a.final, a.meta) != (b.final, b.meta) or sorted(sa.obs) != sorted(sb.obs):
        return False
    if (a.initial_state is None) != (b.initial_state is None) or (
        a.initial_state is not None
        and codec.encode(a.initial_state) != codec.encode(b.initial_state)
    ):
        return False
    pairs = [
        (sa.t_ns, sb.t_ns),
        (sa.actions, sb.actions),
        (sa.states, sb.states),
        (sa.rewards, sb.rewards),
    ] + [(sa.obs[k], sb.obs[k]) for k in sa.obs]
    return all(_same_arrays(x, y) for x, y in pairs)


def chunk_nbytes(chunk: EpisodeChunk) -> int:
    """Bytes of a chunk's arrays (what holding it in memory costs)."""
    s = chunk.steps
    arrays = [s.t_ns, s.actions, *s.obs.values(), s.states, s.rewards]
    n = sum(a.nbytes for a in arrays if a is not None)
    if chunk.initial_state is not None:
        n += chunk.initial_state.flat_state.nbytes + len(chunk.initial_state.model_xml)
    return n


class Ingestor:
    """Turns chunks into committed episodes. ``announce(EpisodeCommitted)`` must not block."""

    def __init__(
        self,
        cfg: StoreConfig,
        keys: Keys,
        index: Index,
        announce: Callable[[EpisodeCommitted], None],
        count_error: Callable[[str, str, str], None],
        dirs: DurableDirs | None = None,
        cell_bound: bool = False,
        encoders: int = 0,
    ):
        """``cell_bound``: commit an episode only if its id begins with its cell id and "-";
        ``encoders``: threads that MCAP-encode stored chunks after their reply (0: the handling
        thread encodes before replying). :meth:`close` stops them."""
        self.cfg = cfg
        self._encoders = (
            ThreadPoolExecutor(encoders, thread_name_prefix="autoil-encode")
            if encoders > 0
            else None
        )
        self.cell_bound = cell_bound
        self.keys = keys
        self.layout = Layout(Path(cfg.root))
        self.dirs = dirs or DurableDirs(self.layout.root)
        self.resends = ResendCheck(self.layout.root, keep_bytes=cfg.max_episode_bytes)
        self.index = index
        self.announce = announce
        self.count_error = count_error
        self.committed = 0
        self._lock = threading.Lock()
        self._pending: dict[str, _Pending] = {}
        self._pending_bytes = 0
        self._quotas = CellQuotas(cfg)

    def close(self) -> None:
        """Stop the encoder threads (queued encodes are dropped: their episodes were not
        committed, and their actors send them again)."""
        if self._encoders is not None:
            self._encoders.shutdown(wait=True, cancel_futures=True)

    # --- table -------------------------------------------------------------------------------
    def stats(self) -> dict[str, int]:
        with self._lock:
            return {
                "pending": len(self._pending),
                "pending_bytes": self._pending_bytes,
                "committed": self.committed,
            }

    def expire(self, now_s: float | None = None) -> int:
        """Drop pending episodes idle for ``pending_ttl_s``; returns how many."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            old = [e for e, p in self._pending.items() if now_s - p.last_s > self.cfg.pending_ttl_s]
            for eid in old:
                self._forget_locked(eid, self._pending.pop(eid))
            self._quotas.expire(now_s)
        for eid in old:
            log.info("dropped idle pending episode %s (its actor resends)", eid)
        return len(old)

    def _forget_locked(self, eid: str, p: _Pending) -> None:
        self._pending_bytes -= p.nbytes
        self._quotas.forget(p.cell, p.nbytes)

    def _entry(self, cell: str, eid: str, nbytes: int) -> _Pending:
        """The pending entry of ``eid`` (made if new) with room for ``nbytes`` more: the store's
        and the cell's own limits (``busy``, naming the limit: one cell fills only its share)."""
        cfg = self.cfg
        with self._lock:
            p = self._pending.get(eid)
            self._quotas.check(cell, p is None, nbytes)
            if p is None and len(self._pending) >= cfg.max_pending_episodes:
                raise StoreError(
                    "busy",
                    f"{len(self._pending)} episodes pending "
                    f"(store.max_pending_episodes={cfg.max_pending_episodes}); retry later",
                )
            if self._pending_bytes + nbytes > cfg.max_pending_bytes:
                raise StoreError(
                    "busy",
                    f"{self._pending_bytes} bytes pending "
                    f"(store.max_pending_bytes={cfg.max_pending_bytes}); retry later",
                )
            if p is None:
                p = self._pending[eid] = _Pending(cell=cell)
                self._quotas.add(cell, 1, 0)
            return p

    def _account(self, p: _Pending, nbytes: int) -> None:
        with self._lock:
            p.nbytes += nbytes
            self._pending_bytes += nbytes
            self._quotas.add(p.cell, 0, nbytes)

    def _drop(self, eid: str, p: _Pending) -> None:
        with self._lock:
            if self._pending.get(eid) is p:
                del self._pending[eid]
                self._forget_locked(eid, p)

    # --- one chunk -----------------------------------------------------------------------------
    def _reject(self, chunk: EpisodeChunk, code: str, key: str, reason: str) -> IngestAck:
        self.count_error(code, key, reason)
        return IngestAck(chunk.episode_id, chunk.seq, "rejected", reason=reason)

    def handle(self, key: str, chunk: EpisodeChunk) -> IngestAck:
        """Answer one chunk received on ``key`` (see the module docstring)."""
        eid, seq = chunk.episode_id, chunk.seq
        cell = self.keys.ingest_cell(key)
        if cell is None or key != self.keys.ingest(cell, eid, seq):
            return self._reject(chunk, "key_mismatch", key, f"key does not match chunk {eid}/{seq}")
        if chunk.meta is not None and chunk.meta.cell != cell:
            return self._reject(
                chunk,
                "cell_id",
                key,
                f"episode {eid} says it is cell {chunk.meta.cell!r}'s but was sent as cell "
                f"{cell!r}'s (the key's cell, which the router binds to the sender's identity)",
            )
        if self.cell_bound and not eid.startswith(cell + "-"):
            return self._reject(
                chunk,
                "cell_id",
                key,
                f"episode id {eid} does not begin with '{cell}-' (store.cell_bound_ids: with "
                "per-cell identities a cell may send only ids that begin with its own cell id)",
            )
        with self._lock:
            self._quotas.admit(cell, time.monotonic())
        row = self.index.episode(eid)
        if row is not None:
            return self._resent(key, chunk, row)
        nbytes = chunk_nbytes(chunk)
        if nbytes > self.cfg.max_chunk_bytes:
            return self._reject(
                chunk,
                "limit",
                key,
                f"chunk of {nbytes} bytes exceeds max_chunk_bytes={self.cfg.max_chunk_bytes}",
            )
        p = self._entry(cell, eid, nbytes)
        if p.cell != cell:
            return self._reject(
                chunk,
                "cell_id",
                key,
                f"chunk {seq} of episode {eid} sent as cell {cell!r}'s; its earlier chunks "
                f"came as cell {p.cell!r}'s",
            )
        with p.lock:
            if p.done:  # committed while this chunk waited for the lock
                return self._resent(key, chunk, self.index.episode(eid))
            p.last_s = time.monotonic()
            status = self._add(p, chunk, nbytes, key)
            if isinstance(status, IngestAck):
                return status
            missing = (
                tuple(i for i in range(p.final_seq + 1) if i not in p.chunks)
                if p.final_seq is not None
                else ()
            )
            if p.final_seq is None or (missing and not chunk.final):
                return IngestAck(eid, seq, status)
            if missing:
                return IngestAck(
                    eid,
                    seq,
                    "incomplete",
                    missing=missing,
                    reason=f"{len(missing)} chunk(s) missing",
                )
            return self._commit(key, eid, seq, p)

    def _resent(self, key: str, chunk: EpisodeChunk, row: dict | None) -> IngestAck:
        """A chunk for a committed episode: ``duplicate``/``committed`` if it is the same data,
        else ``rejected`` (conflict). StoreError("io") when the committed file cannot be read."""
        eid, seq = chunk.episode_id, chunk.seq
        if row is None:  # not reachable: a done entry is indexed before it is marked done
            raise StoreError("busy", f"episode {eid} is being committed; retry later")
        why = self.resends.differs(chunk, row)
        if chunk.final or why:  # the sender ends here: no more chunks to compare
            self.resends.forget(eid)
        if why:
            return self._reject(
                chunk,
                "conflict",
                key,
                (
                    f"conflict: episode id {eid} is already committed "
                    f"(sha256 {row['sha256'][:16]}) with different content: chunk {seq}: {why}. "
                    "The store keeps the committed episode; send this one under a new episode id"
                ),
            )
        return IngestAck(eid, seq, "committed" if chunk.final else "duplicate")

    def _add(self, p: _Pending, chunk: EpisodeChunk, nbytes: int, key: str) -> str | IngestAck:
        """Put the chunk into ``p``: ``stored``/``duplicate``, or a ``rejected`` ack."""
        seq = chunk.seq
        have = p.chunks.get(seq)
        if have is not None:
            if not same_chunk(have, chunk):
                return self._reject(
                    chunk, "conflict", key, f"seq {seq} resent with different bytes"
                )
            return "duplicate"
        if chunk.final and p.final_seq is not None and p.final_seq != seq:
            return self._reject(chunk, "conflict", key, f"final seq {seq}, earlier {p.final_seq}")
        if p.final_seq is not None and seq > p.final_seq:
            return self._reject(chunk, "conflict", key, f"seq {seq} after final {p.final_seq}")
        if p.nbytes + nbytes > self.cfg.max_episode_bytes:
            self._drop(chunk.episode_id, p)
            return self._reject(
                chunk,
                "limit",
                key,
                f"episode exceeds max_episode_bytes={self.cfg.max_episode_bytes}",
            )
        p.chunks[seq] = chunk
        if chunk.final:
            p.final_seq = seq
        self._account(p, nbytes)
        if self._encoders is None or chunk.final:  # the final chunk's commit encodes the rest
            self._encode_ready(p)
        else:
            self._encoders.submit(self._encode_ready, p)
        return "stored"

    def _encode_ready(self, p: _Pending) -> None:
        """MCAP-encode the chunks that are next in seq order, under ``p.enc_lock`` (chunks are
        added under ``p.lock`` and never removed before the commit, so reading them needs only
        the GIL). An encoder thread may run this for an episode already committed or dropped:
        then nothing is left to encode."""
        with p.enc_lock:
            while not p.error and (chunk := p.chunks.get(p.encoded)) is not None:
                try:
                    if p.writer is None:
                        p.writer = EpisodeWriter(self.cfg.compression)
                    p.writer.add_block(chunk.steps)
                except MessageError as exc:
                    p.error, p.writer = str(exc), None
                    return
                except Exception as exc:  # on an encoder thread nothing else would see it
                    log.exception("encoding a chunk failed")
                    p.error, p.writer = f"{type(exc).__name__}: {exc}", None
                    return
                p.encoded += 1

    def _commit(self, key: str, eid: str, seq: int, p: _Pending) -> IngestAck:
        """All chunks are in: write, fsync, rename, index, then ``committed``. Holds ``p.lock``."""
        final = p.chunks[p.final_seq]
        try:
            if p.data is None:
                self._encode_ready(p)  # waits for an encoder thread still at work on it
                if p.error or p.writer is None or p.encoded != p.final_seq + 1:
                    raise ValidationError(p.error or "the blocks were not all encoded")
                p.data, p.writer = p.writer.finish(final.meta, final.initial_state), None
            data = p.data
        except MessageError as exc:
            self._drop(eid, p)
            self.count_error("rejected", key, f"episode {eid}: {exc}")
            return IngestAck(eid, seq, "rejected", reason=f"episode does not assemble: {exc}"[:500])
        path = self.layout.episode(final.meta.task, eid)
        sha = hashlib.sha256(data).hexdigest()
        try:
            self.dirs.ensure(path.parent)  # a new task's directory is fsynced in episodes/
            write_bytes_atomic(path, data)
        except OSError as exc:
            raise StoreError("io", f"cannot write {eid}: {exc}") from exc
        now_ns = time.time_ns()
        self.index.add_episode(final.meta, self.layout.relative(path), len(data), sha, now_ns)
        p.done = True
        self._drop(eid, p)
        with self._lock:
            self.committed += 1
        log.info("committed %s (%d steps, %d bytes)", eid, final.meta.n_steps, len(data))
        self.announce(
            EpisodeCommitted(
                meta=final.meta, size_bytes=len(data), sha256=sha, committed_unix_ns=now_ns
            )
        )
        return IngestAck(eid, seq, "committed")
