"""Queries in flight and the threads that answer queued queries (used by :mod:`bus.session`)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from bus import codec
from bus.errors import BusError, BusTimeout
from bus.messages import LARGEST_MESSAGE_BYTES, ErrorReply

M = TypeVar("M")


class RemoteError(BusError):
    """The other side answered a query with an ``ErrorReply``."""

    def __init__(self, reply: ErrorReply):
        super().__init__(f"{reply.code}: {reply.message}")
        self.code = reply.code
        self.reply = reply


class PendingReply(Generic[M]):
    """A query in flight (see :meth:`Bus.query_bytes_async`); ``result()`` once."""

    def __init__(
        self,
        key: str,
        replies: Any,
        expected: type[M],
        timeout_s: float,
        accept: Callable[[Any], bool] = lambda _reply: True,
    ):
        self.key, self._replies, self._expected, self._timeout_s = key, replies, expected, timeout_s
        self._accept = accept

    def result(self) -> M:
        """Block for the first valid reply, decoded as ``expected`` (raises as ``Bus.query``)."""
        for reply in self._replies:
            if reply.ok is not None and self._accept(reply):
                msg: M | ErrorReply = codec.decode(
                    reply.ok.payload.to_bytes(), (self._expected, ErrorReply)
                )
                if isinstance(msg, ErrorReply):
                    raise RemoteError(msg)
                return msg
        raise BusTimeout(f"no reply on {self.key} within {self._timeout_s:.1f} s")


QUEUED_QUERY_BYTES = 2 * LARGEST_MESSAGE_BYTES
"""Most payload bytes of the queries one :class:`_QueryWorkers` holds (queued or being answered):
two of the largest messages. A query past it waits on Zenoh's thread, as a full queue does."""


def _payload_bytes(query: Any) -> int:
    payload = query.payload
    return 0 if payload is None else len(payload)


class _QueryWorkers:
    """Threads answering queued queries (``Bus.queryable(workers=N)``); ``undeclare`` stops
    them after the queries already queued.

    Bounded twice: ``depth`` queries and ``max_bytes`` of their payloads (a query larger than
    ``max_bytes`` on its own is let in when nothing else is held). Each held query keeps its
    payload alive, so without the byte bound 64 queued 64 MiB ingest chunks would hold 4 GiB."""

    _queue: queue.Queue[Any]

    def __init__(
        self,
        answer: Callable[[Any], None],
        n: int,
        name: str,
        depth: int = 64,
        max_bytes: int = QUEUED_QUERY_BYTES,
    ):
        self._answer, self._queue = answer, queue.Queue(maxsize=depth)
        self._max_bytes, self._held_bytes = max_bytes, 0
        self._released = threading.Condition()
        self._threads = [
            threading.Thread(target=self._run, name=f"{name} #{i}", daemon=True) for i in range(n)
        ]
        for t in self._threads:
            t.start()

    def put(self, query: Any) -> None:
        """Queue ``query``; blocks Zenoh's thread while the queue or its bytes are full
        (backpressure: nothing is dropped)."""
        size = _payload_bytes(query)
        with self._released:
            while self._held_bytes and self._held_bytes + size > self._max_bytes:
                self._released.wait()
            self._held_bytes += size
        self._queue.put((query, size))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            query, size = item
            try:
                self._answer(query)
            finally:
                del query, item  # dropping the query sends its final reply marker
                with self._released:
                    self._held_bytes -= size
                    self._released.notify_all()

    def undeclare(self) -> None:
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join(timeout=5)
