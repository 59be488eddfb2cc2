"""Queries in flight and the threads that answer queued queries (used by :mod:`bus.session`)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from bus import codec
from bus.errors import BusError, BusTimeout
from bus.messages import ErrorReply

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


class _QueryWorkers:
    """Threads answering queued queries (``Bus.queryable(workers=N)``); ``undeclare`` stops
    them after the queries already queued."""

    _queue: queue.Queue[Any]

    def __init__(self, answer: Callable[[Any], None], n: int, name: str, depth: int = 64):
        self._answer, self._queue = answer, queue.Queue(maxsize=depth)
        self._threads = [
            threading.Thread(target=self._run, name=f"{name} #{i}", daemon=True) for i in range(n)
        ]
        for t in self._threads:
            t.start()

    def put(self, query: Any) -> None:
        self._queue.put(query)  # blocks Zenoh's thread while every worker is busy: backpressure

    def _run(self) -> None:
        while (query := self._queue.get()) is not None:
            try:
                self._answer(query)
            finally:
                del query  # dropping the query sends its final reply marker

    def undeclare(self) -> None:
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join(timeout=5)
