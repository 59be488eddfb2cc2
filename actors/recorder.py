"""Recording an episode while it runs, and handing its chunks off the control loop.

``EpisodeRecorder.add`` appends one step to in-memory buffers (no I/O); every ``chunk_steps``
steps (sooner where the next step would take the chunk's arrays past ``chunk_bytes``, at most
``bus.messages.episode.CHUNK_BYTES``: what a receiver accepts) it cuts an ``EpisodeChunk`` and
puts it into a :class:`ChunkPipe`, a bounded queue drained by a writer thread that hands chunks
to a :class:`ChunkSink` (the disk spool on the way to the store, or a local directory of MCAP
files). The control loop therefore never waits for a disk or the bus.

Overflow policy: episode data is never dropped. When the pipe is full (the sink is slower than
the robot for ``capacity`` chunks in a row), ``put`` waits; the time spent waiting is counted in
``ChunkPipe.stats()["backpressure_s"]`` and reported. A sink error (e.g. ``SpoolFull``) is kept
and raised to the control loop at the next ``put`` or at ``flush``, which stops collection with
that error's message instead of losing data.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from bus.messages import EpisodeChunk, EpisodeMeta, InitialState, StepBlock
from bus.messages.episode import CHUNK_BYTES

STEP_OVERHEAD_BYTES = 4096
"""Room per step block for what its arrays' bytes leave out (t_ns, dtype and shape headers)."""

log = logging.getLogger("autoil.actor.recorder")


class ChunkSink(Protocol):
    """Where chunks go; ``put`` may block on disk or network (it runs on the pipe's thread)."""

    def put(self, chunk: EpisodeChunk) -> None: ...


class ChunkPipe:
    """A bounded queue of chunks and the thread that feeds them to a sink, in order."""

    def __init__(self, sink: ChunkSink, capacity: int = 64):
        self.sink = sink
        self._q: queue.Queue[EpisodeChunk | None] = queue.Queue(maxsize=capacity)
        self._error: BaseException | None = None
        self._backpressure_s = 0.0
        self._chunks = 0
        self._done = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="chunk-pipe", daemon=True)
        self._thread.start()

    def put(self, chunk: EpisodeChunk) -> None:
        """Queue a chunk; waits only when ``capacity`` chunks are already queued."""
        self._raise_pending()
        try:
            self._q.put_nowait(chunk)
        except queue.Full:
            t0 = time.monotonic()
            self._q.put(chunk)
            self._backpressure_s += time.monotonic() - t0
            log.warning("chunk pipe full: the sink is slower than collection")

    def flush(self, timeout_s: float | None = None) -> None:
        """Wait until every queued chunk reached the sink; raises the sink's error if any."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._done:
            while self._q.unfinished_tasks and self._error is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"{self._q.unfinished_tasks} chunks still queued")
                self._done.wait(0.1 if left is None else min(0.1, left))
        self._raise_pending()

    def close(self) -> None:
        """Flush, then stop the thread."""
        try:
            self.flush()
        finally:
            self._q.put(None)
            self._thread.join(timeout=10)

    def stats(self) -> dict[str, float]:
        return {
            "queued": self._q.qsize(),
            "chunks": self._chunks,
            "backpressure_s": round(self._backpressure_s, 4),
        }

    def _raise_pending(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        while True:
            chunk = self._q.get()
            try:
                if chunk is None:
                    return
                if self._error is None:
                    self.sink.put(chunk)
                    self._chunks += 1
            except BaseException as exc:  # kept for the control loop to raise
                log.error("sink refused chunk %s/%s: %s", chunk.episode_id, chunk.seq, exc)
                self._error = exc
            finally:
                self._q.task_done()
                with self._done:
                    self._done.notify_all()


class EpisodeRecorder:
    """Buffers one episode's steps and emits them as ``EpisodeChunk`` s of ``chunk_steps``."""

    def __init__(self, pipe: ChunkPipe, chunk_steps: int = 50, chunk_bytes: int = CHUNK_BYTES):
        if chunk_steps < 1:
            raise ValueError("chunk_steps must be >= 1")
        if not STEP_OVERHEAD_BYTES < chunk_bytes <= CHUNK_BYTES:
            raise ValueError(f"chunk_bytes must lie in ({STEP_OVERHEAD_BYTES}, {CHUNK_BYTES}]")
        self.pipe = pipe
        self.chunk_steps = chunk_steps
        self.chunk_bytes = chunk_bytes
        """Most bytes of one chunk's step block (its arrays plus ``STEP_OVERHEAD_BYTES``)."""
        self.episode_id: str | None = None
        self._seq = 0
        self._n = 0
        self._reset_buffers()

    def _reset_buffers(self) -> None:
        self._t: list[int] = []
        self._bytes = STEP_OVERHEAD_BYTES
        self._actions: list[np.ndarray] = []
        self._states: list[np.ndarray] = []
        self._obs: dict[str, list[np.ndarray]] = {}

    @property
    def n_steps(self) -> int:
        """Steps recorded in the current episode so far."""
        return self._n

    def begin(self, episode_id: str) -> None:
        """Start recording ``episode_id`` (the previous episode must have been finished)."""
        if self.episode_id is not None:
            raise RuntimeError(f"episode {self.episode_id} was not finished")
        self.episode_id, self._seq, self._n = episode_id, 0, 0
        self._templates: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        self._reset_buffers()

    def add(
        self,
        t_ns: int,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        state: np.ndarray | None = None,
    ) -> None:
        """Record one step: the observation seen at ``t_ns`` and the action taken after it."""
        if self.episode_id is None:
            raise RuntimeError("add before begin")
        if self._n == 0:  # shapes for an empty final block (n a multiple of chunk_steps)
            self._templates = {k: (np.shape(v), np.asarray(v).dtype) for k, v in obs.items()}
            self._templates["/action"] = (np.shape(action), np.dtype(np.float32))
            if state is not None:
                self._templates["/state"] = (np.shape(state), np.dtype(np.float64))
        action = np.asarray(action, dtype=np.float32)
        state = None if state is None else np.asarray(state, dtype=np.float64)
        nbytes = 8 + action.nbytes + (0 if state is None else state.nbytes)
        nbytes += sum(np.asarray(v).nbytes for v in obs.values())
        if STEP_OVERHEAD_BYTES + nbytes > self.chunk_bytes:
            raise ValueError(
                f"one step of {nbytes} bytes does not fit a chunk of {self.chunk_bytes} bytes"
            )
        if self._t and self._bytes + nbytes > self.chunk_bytes:
            self.pipe.put(self._cut(final=False))
        self._bytes += nbytes
        self._t.append(int(t_ns))
        self._actions.append(action)
        if state is not None:
            self._states.append(state)
        for key, value in obs.items():
            self._obs.setdefault(key, []).append(value)
        self._n += 1
        if len(self._t) >= self.chunk_steps:
            self.pipe.put(self._cut(final=False))

    def finish(self, meta: EpisodeMeta, initial_state: InitialState | None) -> None:
        """Emit the final chunk (metadata, initial state) and end the episode."""
        if meta.episode_id != self.episode_id or meta.n_steps != self._n:
            raise ValueError(
                f"meta says {meta.episode_id}/{meta.n_steps} steps, recorded "
                f"{self.episode_id}/{self._n}"
            )
        self.pipe.put(self._cut(final=True, meta=meta, initial_state=initial_state))
        self.episode_id = None

    def abandon(self) -> None:
        """Forget the current episode (e.g. the cell failed mid-episode); nothing is emitted
        for its remaining steps, and chunks already emitted stay unfinished in the sink."""
        self.episode_id = None
        self._reset_buffers()

    def _cut(
        self,
        final: bool,
        meta: EpisodeMeta | None = None,
        initial_state: InitialState | None = None,
    ) -> EpisodeChunk:
        if self._t:
            block = StepBlock(
                t_ns=np.asarray(self._t, dtype=np.int64),
                actions=np.stack(self._actions),
                obs={k: np.stack(v) for k, v in self._obs.items()},
                states=np.stack(self._states) if self._states else None,
            )
        else:
            block = self._empty_block()
        chunk = EpisodeChunk(
            episode_id=self.episode_id or "",
            seq=self._seq,
            final=final,
            steps=block,
            meta=meta,
            initial_state=initial_state,
        )
        self._seq += 1
        self._reset_buffers()
        return chunk

    def _empty_block(self) -> StepBlock:
        """A 0-step block with the episode's keys and shapes (or bare, for a 0-step episode)."""
        t = dict(self._templates)
        action_shape, _ = t.pop("/action", ((0,), np.dtype(np.float32)))
        state = t.pop("/state", None)
        return StepBlock(
            t_ns=np.zeros(0, dtype=np.int64),
            actions=np.zeros((0, *action_shape), dtype=np.float32),
            obs={k: np.zeros((0, *shape), dtype=dt) for k, (shape, dt) in t.items()},
            states=None if state is None else np.zeros((0, *state[0]), dtype=np.float64),
        )
