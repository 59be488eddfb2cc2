"""Delivery of spooled episodes to the store, and the actor's EpisodeSink on top of it.

The actor's control loop only ever calls :meth:`DeliverySink.submit`, which writes the chunks to
the :class:`actors.spool.Spool` (a disk write, no bus) and wakes the :class:`Deliverer`. The
deliverer's daemon thread sends every sealed episode, oldest first, as ``EpisodeChunk`` queries on
``Keys.ingest(episode_id, seq)`` and acts on the store's ``IngestAck``:

- ``stored`` / ``duplicate``: next chunk. After the final chunk they mean "not committed yet":
  back off and send the final chunk again.
- ``committed``: the episode is durable; :meth:`Spool.mark_committed` ends its spool entry.
- ``incomplete``: resend the ``missing`` seqs, then the final chunk again.
- ``rejected``: the episode moves to ``SPOOL/rejected/`` with the reason (logged, counted).
- no answer (``BusTimeout``), ``RemoteError``, an undecodable or mismatched reply, any other
  failure: back off (exponential with jitter) and retry the same chunk, forever.

Up to ``max_in_flight`` non-final chunks of an episode are in flight at once (pipelined
queries; the final chunk goes once all of them are answered), and the next episode's chunks
go out while the store commits the previous one (its final chunk's ack is settled after them).
Spooled bytes are checked by decoding them and then sent as they are (no re-encoding).

Delivery is at-least-once; the store's ingest is idempotent on (episode_id, seq).
"""

from __future__ import annotations

import logging
import random
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from actors.spool import Spool
from bus import codec
from bus.errors import MessageError
from bus.messages import EpisodeChunk, IngestAck
from bus.session import Bus, PendingReply

log = logging.getLogger("autoil.actors.delivery")


class _EpisodeDone(Exception):
    """Internal: the current episode's spool entry ended (committed or rejected)."""


@dataclass
class _Final:
    """An episode whose final chunk was sent: its ack is settled after the next episode's
    chunks went out (the store commits one while the next one travels)."""

    episode_id: str
    final_seq: int
    seqs: list[int]
    pending: PendingReply | None


class Deliverer:
    """A daemon thread that empties the spool into the store; never blocks its callers."""

    def __init__(
        self,
        bus: Bus,
        spool: Spool,
        *,
        timeout_s: float = 10.0,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        idle_poll_s: float = 1.0,
        rng: random.Random | None = None,
        max_in_flight: int = 4,
    ):
        """``timeout_s``: per-chunk query timeout; backoff doubles from ``backoff_initial_s`` up
        to ``backoff_max_s`` (each delay scaled by a random factor in [0.5, 1)); ``idle_poll_s``:
        how often an idle deliverer looks at the spool without being woken; ``max_in_flight``:
        most chunk queries of one episode awaiting their ack at once (1: one at a time)."""
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ValueError("need 0 < backoff_initial_s <= backoff_max_s")
        if max_in_flight < 1:
            raise ValueError("max_in_flight must be >= 1")
        self.max_in_flight = max_in_flight
        self.bus, self.spool = bus, spool
        self.timeout_s = timeout_s
        self.backoff_initial_s, self.backoff_max_s = backoff_initial_s, backoff_max_s
        self.idle_poll_s = idle_poll_s
        self._rng = rng or random.Random()
        self._cells: dict[str, str] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._idle = threading.Condition()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._failing = False
        self._counts = {
            "sent_chunks": 0,
            "committed_episodes": 0,
            "rejected_episodes": 0,
            "retries": 0,
            "incomplete_acks": 0,
        }
        self._last_error = ""

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the delivery thread (daemon); returns at once."""
        if self._thread is not None:
            raise RuntimeError("Deliverer already started")
        self._thread = threading.Thread(target=self._run, name="autoil-deliverer", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Look at the spool now (called after an append); never blocks."""
        self._wake.set()

    def stop(self, drain_timeout_s: float = 0) -> bool:
        """Optionally wait up to ``drain_timeout_s`` for an empty spool, then stop the thread.

        Returns True when nothing was pending at stop. An in-flight query may delay the join by
        up to ``timeout_s``. Whatever is left stays in the spool for the next start. Idempotent.
        """
        drained = self.wait_idle(drain_timeout_s) if drain_timeout_s > 0 else self._empty()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(self.timeout_s + self.backoff_max_s + 1.0)
        return drained

    def wait_idle(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until no sealed episode is pending; True when none is."""
        with self._idle:
            return self._idle.wait_for(self._empty, timeout=timeout_s)

    def _empty(self) -> bool:
        return not self.spool.pending()

    def stats(self) -> dict[str, Any]:
        """Counters, the last error and the backlog (episodes, bytes), for telemetry."""
        with self._lock:
            out: dict[str, Any] = dict(self._counts, last_error=self._last_error)
        out["backlog_episodes"] = len(self.spool.pending())
        out["backlog_bytes"] = self.spool.size_bytes()
        out["store_reachable"] = not self._failing  # False while the latest attempt failed
        return out

    # --- the loop ----------------------------------------------------------------------------
    def _run(self) -> None:
        errors = 0  # consecutive unexpected failures (disk...), for their backoff
        while not self._stop.is_set():
            pending = self.spool.pending()
            if not pending:
                self._notify_idle()
                self._wake.wait(self.idle_poll_s)
                self._wake.clear()
                continue
            last: _Final | None = None  # an episode whose final chunk awaits its ack
            for episode_id in [*pending, None]:
                if self._stop.is_set():
                    break
                begun, errors = (
                    self._guarded(self._begin, episode_id, errors)
                    if episode_id is not None
                    else (None, errors)
                )
                if last is not None:  # the next episode's chunks went out while it committed
                    _, errors = self._guarded(self._finish, last, errors)
                    self._notify_idle()
                last = begun
        self._notify_idle()

    def _guarded(self, step: Callable[[Any], Any], arg: Any, errors: int) -> tuple[Any, int]:
        """``step(arg)``, its result and the count of consecutive unexpected failures."""
        try:
            return step(arg), 0
        except _EpisodeDone:
            return None, 0
        except Exception as exc:  # a disk error etc. must not kill the thread
            log.exception("delivering episode %s failed", getattr(arg, "episode_id", arg))
            self._failed(f"{type(exc).__name__}: {exc}", attempt=errors)
            return None, errors + 1

    def _notify_idle(self) -> None:
        with self._idle:
            self._idle.notify_all()

    def _begin(self, episode_id: str) -> _Final:
        """Send a sealed episode's non-final chunks (pipelined), then its final chunk without
        waiting for the ack (see :meth:`_finish`). Raises _EpisodeDone if the entry ended."""
        seqs, final_seq = self.spool.seqs(episode_id)
        assert final_seq is not None, "pending episodes are sealed"
        self._send_pipelined(episode_id, [seq for seq in seqs if seq != final_seq])
        key = self._key(episode_id, final_seq)
        payload = self._payload(episode_id, final_seq)
        try:
            pending = self.bus.query_bytes_async(key, payload, IngestAck, self.timeout_s)
        except Exception as exc:  # a Zenoh error at send: _finish sends it again
            log.debug("sending %s failed: %s", key, exc)
            pending = None
        return _Final(episode_id, final_seq, seqs, pending)

    def _finish(self, f: _Final) -> None:
        """Settle an episode's final chunk until its spool entry ends (raises _EpisodeDone)
        or stop: its first ack, then resent as the store asks."""
        ack = None
        if f.pending is not None:
            try:
                ack = f.pending.result()
                if ack.episode_id != f.episode_id or ack.seq != f.final_seq:
                    raise MessageError(
                        f"ack for {ack.episode_id}/{ack.seq} answers {f.pending.key}"
                    )
            except Exception as exc:  # BusTimeout, RemoteError, MessageError, Zenoh errors
                self._failed(f"{f.pending.key}: {type(exc).__name__}: {exc}", 0)
                ack = None
            else:
                self._answered(0)
                self._outcome(f.episode_id, f.final_seq, ack, final=True)
        rounds = 1 if ack is not None else 0
        while not self._stop.is_set():
            if ack is not None and ack.status == "incomplete":
                self._resend_missing(f.episode_id, ack.missing, f.seqs)
            ack = self._send(f.episode_id, f.final_seq, final=True)
            if ack is None:
                return
            rounds += 1
            if rounds > 1:  # the store keeps answering incomplete or stored: do not spin
                self._failed(f"episode {f.episode_id}: final chunk answered {ack.status!r}", rounds)

    def _resend_missing(self, episode_id: str, missing: tuple[int, ...], seqs: list[int]) -> None:
        with self._lock:
            self._counts["incomplete_acks"] += 1
        final_seq = seqs[-1]
        unknown = sorted(set(missing) - set(seqs))
        if unknown:
            self._reject(episode_id, f"store reports seqs {unknown} missing, the spool lacks them")
        log.info("store is missing seqs %s of episode %s: resending", list(missing), episode_id)
        for seq in sorted(set(missing) - {final_seq}):
            self._send(episode_id, seq, final=False)

    def _key(self, episode_id: str, seq: int) -> str:
        """The ingest key of one chunk: it names the episode's cell (its final chunk's
        ``meta.cell``, read once per episode), which the store binds the episode to."""
        cell = self._cells.get(episode_id)
        if cell is None:
            _seqs, final_seq = self.spool.seqs(episode_id)
            assert final_seq is not None, "pending episodes are sealed"
            meta = codec.decode(self._payload(episode_id, final_seq), EpisodeChunk).meta
            assert meta is not None, "a final chunk carries the metadata"
            if len(self._cells) >= 64:  # one episode at a time is delivered: keep a few
                self._cells.clear()
            cell = self._cells[episode_id] = meta.cell
        return self.bus.keys.ingest(cell, episode_id, seq)

    def _payload(self, episode_id: str, seq: int) -> bytes:
        """The spooled bytes of one chunk, checked by decoding (unreadable: rejected locally)."""
        data = self.spool.read(episode_id, seq)
        try:
            chunk = codec.decode(data, EpisodeChunk)
            if (chunk.episode_id, chunk.seq) != (episode_id, seq):
                raise MessageError(f"the file holds chunk {chunk.episode_id}/{chunk.seq}")
        except MessageError as exc:
            self._reject(episode_id, f"spooled chunk {seq} is unreadable: {exc}")
        return data

    def _send_pipelined(self, episode_id: str, seqs: list[int]) -> None:
        """Send non-final chunks with up to ``max_in_flight`` queries awaiting their acks.

        A chunk whose pipelined query fails is sent again by :meth:`_send` (backoff, retries).
        """
        in_flight: deque[tuple[int, Any]] = deque()

        def settle() -> None:
            seq, pending = in_flight.popleft()
            try:
                ack = pending.result()
                if ack.episode_id != episode_id or ack.seq != seq:
                    raise MessageError(f"ack for {ack.episode_id}/{ack.seq} answers {pending.key}")
            except Exception as exc:  # BusTimeout, RemoteError, MessageError, Zenoh errors
                self._failed(f"{pending.key}: {type(exc).__name__}: {exc}", 0)
                self._send(episode_id, seq, final=False)
                return
            self._answered(0)
            self._outcome(episode_id, seq, ack, final=False)

        for seq in seqs:
            if self._stop.is_set():
                return
            if len(in_flight) >= self.max_in_flight:
                settle()
            key = self._key(episode_id, seq)
            payload = self._payload(episode_id, seq)
            try:
                pending = self.bus.query_bytes_async(key, payload, IngestAck, self.timeout_s)
            except Exception as exc:  # a Zenoh error at send: the blocking path retries
                self._failed(f"{key}: {type(exc).__name__}: {exc}", 0)
                self._send(episode_id, seq, final=False)
                continue
            in_flight.append((seq, pending))
        while in_flight and not self._stop.is_set():
            settle()

    def _send(self, episode_id: str, seq: int, *, final: bool) -> IngestAck | None:
        """Send one chunk until the store answers it; None when stopping.

        Raises _EpisodeDone after ``committed`` or ``rejected`` (the spool entry has ended).
        """
        payload = self._payload(episode_id, seq)
        key = self._key(episode_id, seq)
        attempt = 0
        while not self._stop.is_set():
            try:
                ack = self.bus.query_bytes(key, payload, IngestAck, timeout_s=self.timeout_s)
                if ack.episode_id != episode_id or ack.seq != seq:
                    raise MessageError(f"ack for {ack.episode_id}/{ack.seq} answers {key}")
            except Exception as exc:  # BusTimeout, RemoteError, MessageError, Zenoh errors
                self._failed(f"{key}: {type(exc).__name__}: {exc}", attempt)
                attempt += 1
                continue
            self._answered(attempt)
            return self._outcome(episode_id, seq, ack, final=final)
        return None

    def _outcome(self, episode_id: str, seq: int, ack: IngestAck, *, final: bool) -> IngestAck:
        """Act on one ack (raises _EpisodeDone on ``committed`` / ``rejected``)."""
        if ack.status == "committed":
            self._commit(episode_id)
        if ack.status == "rejected":
            self._reject(episode_id, ack.reason or "(no reason given)")
        if ack.status == "incomplete" and not final:
            log.warning(
                "store answered incomplete to non-final chunk %s/%s; going on", episode_id, seq
            )
        return ack

    # --- outcomes ----------------------------------------------------------------------------
    def _commit(self, episode_id: str) -> None:
        self.spool.mark_committed(episode_id)
        with self._lock:
            self._counts["committed_episodes"] += 1
        log.info("episode %s committed by the store", episode_id)
        raise _EpisodeDone

    def _reject(self, episode_id: str, reason: str) -> None:
        dest = self.spool.mark_rejected(episode_id, reason)
        with self._lock:
            self._counts["rejected_episodes"] += 1
        log.error("episode %s rejected: %s (kept in %s)", episode_id, reason, dest)
        raise _EpisodeDone

    def _answered(self, attempts: int) -> None:
        with self._lock:
            self._counts["sent_chunks"] += 1
        if self._failing:
            log.info("store answering again after %d retries", attempts)
            self._failing = False

    def _failed(self, error: str, attempt: int) -> None:
        """Count one failure and sleep its backoff (interrupted by stop)."""
        with self._lock:
            self._counts["retries"] += 1
            self._last_error = error[:500]
        if not self._failing:
            log.warning("delivery failing, retrying with backoff: %s", error[:300])
            self._failing = True
        else:
            log.debug("delivery retry %d: %s", attempt, error[:300])
        delay = min(self.backoff_max_s, self.backoff_initial_s * 2 ** min(attempt, 30))
        self._stop.wait(delay * (0.5 + 0.5 * self._rng.random()))


class DeliverySink:
    """The actor's EpisodeSink (``autoil.core``): spool an episode's chunks, wake the deliverer."""

    def __init__(self, spool: Spool, deliverer: Deliverer):
        self.spool, self.deliverer = spool, deliverer

    def submit(self, episode_chunks: list[EpisodeChunk]) -> None:
        """Spool one whole episode (seqs 0..k, only k final); blocks on disk writes only.

        Raises SpoolFull (nothing written) or ValueError on a malformed chunk list.
        """
        chunks = list(episode_chunks)
        if not chunks or len({c.episode_id for c in chunks}) != 1:
            raise ValueError("submit takes the chunks of exactly one episode")
        if sorted(c.seq for c in chunks) != list(range(len(chunks))):
            raise ValueError(f"chunk seqs must be 0..{len(chunks) - 1} without gaps")
        if [c.final for c in sorted(chunks, key=lambda c: c.seq)][-1:] != [True] or sum(
            c.final for c in chunks
        ) != 1:
            raise ValueError("exactly the last chunk of an episode must be final")
        self.spool.append_episode(chunks)
        self.deliverer.wake()
