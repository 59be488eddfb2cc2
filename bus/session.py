"""The Zenoh session wrapper: typed publish/subscribe, query/queryable, liveliness.

``Bus`` owns one ``zenoh.Session`` built from a :class:`bus.config.BusConfig`. Everything it
sends is a message dataclass encoded by :mod:`bus.codec`; everything it receives is decoded and
validated before a handler sees it. A message that fails is logged, counted in
``bus.errors_by_code`` and dropped (subscribers) or answered with an ``ErrorReply`` (queryables);
it never reaches the handler and never crashes the process. A handler that raises is logged and
counted too.

Handlers run on Zenoh's threads: keep them short, or hand work to a queue.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import zenoh

from bus import codec
from bus.config import BusConfig
from bus.errors import BusError, BusTimeout, ConfigError, KeyMismatch, MessageError, SchemaError
from bus.keys import Keys, check_id
from bus.messages import LARGEST_MESSAGE_BYTES, ErrorReply
from bus.queries import PendingReply, RemoteError, _QueryWorkers

# are also imported from here (actors.delivery, callers of Bus.query)

log = logging.getLogger("autoil.bus")
M = TypeVar("M")

ZENOH_MAX_MESSAGE_BYTES = LARGEST_MESSAGE_BYTES + 2**20
"""Zenoh's ``transport/link/rx/max_message_size`` on every session (Zenoh's default is 1 GiB): the
largest message of the bus plus 1 MiB for Zenoh's own headers (key, attachment). A larger message
is dropped by the receiving transport before it is reassembled, so it never costs its size in
memory; the shipped ``broker_cfg/*.json5`` set the same value for a stock ``zenohd``."""


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """A ``zenoh.Config``: the JSON5 file first (if any), then mode, endpoints, scouting, lease
    and the transport's message cap (:data:`ZENOH_MAX_MESSAGE_BYTES`)."""
    try:
        zc = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    except Exception as exc:  # zenoh raises its own ZError for unreadable or invalid files
        raise ConfigError(f"cannot read Zenoh config {cfg.zenoh_config}: {exc}") from exc
    connect, listen = cfg.endpoints()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    if connect:
        zc.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        zc.insert_json5("listen/endpoints", json.dumps(list(listen)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("transport/link/tx/lease", json.dumps(cfg.lease_ms))
    zc.insert_json5("transport/link/rx/max_message_size", json.dumps(ZENOH_MAX_MESSAGE_BYTES))
    return zc


def authenticates(cfg: BusConfig, zc: zenoh.Config | None = None) -> bool:
    """Whether ``cfg``'s Zenoh config (``zc``: already built from it) authenticates the session
    (a user/password or TLS endpoints)."""
    if not cfg.zenoh_config:
        return False
    zc = zc if zc is not None else zenoh_config(cfg)
    user = json.loads(zc.get_json("transport/auth/usrpwd/user") or "null")
    endpoints = zc.get_json("connect/endpoints") + zc.get_json("listen/endpoints")
    return bool(user) or '"tls/' in endpoints or '"quic/' in endpoints  # endpoints: JSON text


def _close_session(session: zenoh.Session) -> None:
    try:
        if not session.is_closed():
            session.close()
    except Exception:  # at interpreter exit nothing is left to tell
        pass


class Bus:
    """One process's connection to the fleet. Use as a context manager."""

    def __init__(self, cfg: BusConfig, role: str, node_id: str):
        self.cfg = cfg
        self.keys = Keys(cfg.fleet)
        self.role = role
        self.node_id = node_id
        self.errors_by_code: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        zc = zenoh_config(cfg)  # read once; ConfigError on a bad file
        self.authenticated = authenticates(cfg, zc)
        """The Zenoh config authenticates this session (a secure fleet: signing is required)."""
        try:
            self.session = zenoh.open(zc)
        except ConfigError:
            raise
        except Exception as exc:
            connect, listen = cfg.endpoints()
            raise BusError(
                f"cannot open a Zenoh {cfg.mode} session (connect={list(connect)}, "
                f"listen={list(listen)}): {exc}"
            ) from exc
        self._token = self.session.liveliness().declare_token(self.keys.alive(role, node_id))
        self.verify_repliers = (
            self.authenticated if cfg.verify_repliers == "auto" else bool(cfg.verify_repliers)
        )
        self._role_zids: dict[str, set[str]] = {}
        self._role_refreshed: dict[str, float] = {}
        # An open Zenoh session keeps the interpreter from exiting: close it at exit at the latest.
        self._finalizer = weakref.finalize(self, _close_session, self.session)

    # --- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""
        with self._lock:
            declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
        if not self.session.is_closed():
            try:
                self._token.undeclare()
                self.session.close()
            except Exception as exc:  # e.g. a peer that stopped answering: closing timed out
                log.warning("closing the Zenoh session: %s", exc)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _keep(self, entity: Any) -> Any:
        with self._lock:
            self._declared.append(entity)
        return entity

    def count_error(self, code: str, where: str, detail: str) -> None:
        """Count and log one rejected input (``code`` from the MessageError family). A flood
        logs a little: the first 20 of each code, then every 1000th (with the count)."""
        with self._lock:
            self.errors_by_code[code] += 1
            n = self.errors_by_code[code]
        if n <= 20 or n % 1000 == 0:
            log.warning("rejected input on %s [%s] (%d so far): %s", where, code, n, detail[:300])

    # --- publish / subscribe -----------------------------------------------------------------
    def put(self, key: str, msg: Any, *, best_effort: bool = False) -> None:
        """Publish one message. ``best_effort``: dropped rather than blocking under congestion."""
        cc = zenoh.CongestionControl.DROP if best_effort else zenoh.CongestionControl.BLOCK
        self.session.put(key, codec.encode(msg), congestion_control=cc)

    def publisher(self, key: str, *, best_effort: bool = False) -> Callable[[Any], None]:
        """A declared publisher for repeated puts on one key: returns ``send(msg)``."""
        cc = zenoh.CongestionControl.DROP if best_effort else zenoh.CongestionControl.BLOCK
        pub = self._keep(self.session.declare_publisher(key, congestion_control=cc))
        return lambda msg: pub.put(codec.encode(msg))

    def subscribe(
        self, key: str, expected: type[M] | tuple[type, ...], handler: Callable[[str, M], None]
    ) -> None:
        """Call ``handler(key, msg)`` for every valid message of the expected type on ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                payload = sample.payload
                codec.check_size(len(payload), expected)  # before copying it out of Zenoh
                msg = codec.decode(payload.to_bytes(), expected)
            except MessageError as exc:
                self.count_error(exc.code, k, str(exc))
                return
            try:
                handler(k, msg)
            except Exception as exc:  # a handler bug must not kill Zenoh's thread
                self.count_error("handler", k, f"{type(exc).__name__}: {exc}")
                log.exception("subscriber handler failed on %s", k)

        self._keep(self.session.declare_subscriber(key, on_sample))

    # --- query / queryable -------------------------------------------------------------------
    def queryable(
        self,
        key: str,
        expected: type[M] | tuple[type, ...] | None,
        handler: Callable[[str, M | None], Any],
        *,
        complete: bool = True,
        workers: int = 0,
        exact: bool = False,
    ) -> None:
        """Answer queries on ``key``: ``handler(key, request_or_None) -> reply message``.

        ``exact``: a query on a wildcard that includes ``key`` (``store/checkpoints/*``) gets
        an ErrorReply ``key_mismatch``, never the handler (for endpoints that change state).

        Undecodable requests are answered with an ``ErrorReply`` without calling the handler. A
        handler may raise ``MessageError`` to answer with an ``ErrorReply`` of that code. With
        ``workers`` > 0 the queries are answered by that many threads of their own, fed by a
        bounded queue, so Zenoh's receive thread goes back to reading the next query while one
        is handled (the handler must then be thread-safe); a full queue holds Zenoh's thread
        back (backpressure), it drops nothing.
        """

        concrete = "*" not in key and "$" not in key

        def answer(query: zenoh.Query) -> None:
            k = key if concrete else str(query.key_expr)
            try:
                if exact and str(query.key_expr) != key:
                    raise KeyMismatch(
                        f"{key} answers queries on its exact key only, not on "
                        f"{str(query.key_expr)[:200]!r}"
                    )
                request = None
                payload = query.payload
                if payload is not None and expected is not None:
                    codec.check_size(len(payload), expected)  # before copying it out of Zenoh
                    request = codec.decode(payload.to_bytes(), expected)
                elif expected is not None:
                    raise SchemaError("this query needs a payload")
                reply = handler(k, request)
            except MessageError as exc:
                self.count_error(exc.code, k, str(exc))
                reply = ErrorReply(code=exc.code, message=str(exc)[:2000])
            except Exception as exc:
                self.count_error("handler", k, f"{type(exc).__name__}: {exc}")
                log.exception("queryable handler failed on %s", k)
                reply = ErrorReply(code="internal", message=f"{type(exc).__name__}: {exc}"[:2000])
            if reply is not None:
                try:
                    query.reply(k, codec.encode(reply))
                except Exception as exc:  # the querier may be gone
                    log.debug("reply on %s failed: %s", k, exc)

        on_query = answer
        if workers > 0:
            pool = _QueryWorkers(answer, workers, f"queryable {key}")
            self._keep(pool)
            on_query = pool.put
        self._keep(self.session.declare_queryable(key, on_query, complete=complete))

    # --- authenticated replies (design notes, "Authenticated replies") -----------------------
    def role_zids(self, role: str, refresh: bool = False) -> set[str]:
        """Zenoh ids of the sessions answering ``heartbeat/<role>/*`` (cached; ``refresh``
        asks again, at most once a second per role)."""
        now = time.monotonic()
        stale = refresh and now - self._role_refreshed.get(role, -1e9) >= 1.0
        if stale or role not in self._role_zids:
            self._role_refreshed[role] = now
            key = f"{self.keys.root}/heartbeat/{check_id(role, 'role')}/*"
            timeout = min(2.0, self.cfg.query_timeout_s)
            zids = {
                str(r.replier_id.zid)
                for r in self.session.get(key, timeout=timeout)
                if r.ok is not None and r.replier_id is not None
            }
            self._role_zids[role] = zids
        return self._role_zids[role]

    def _accept(self, key: str) -> Callable[[Any], bool]:
        """A check of one query's replies: from a session of ``keys.replier_role(key)``."""
        role = self.keys.replier_role(key) if self.verify_repliers else None
        if role is None:
            return lambda _reply: True

        def accept(reply: Any) -> bool:
            rid = reply.replier_id
            zid = str(rid.zid) if rid is not None else "unknown"
            if zid in self.role_zids(role) or zid in self.role_zids(role, refresh=True):
                return True
            self.count_error(
                "forged_reply",
                key,
                f"a reply from Zenoh id {zid}, which is no "
                f"{role} (no heartbeat/{role}/* answer from it): dropped",
            )
            return False

        return accept

    def _routing(self, key: str, every: bool = False) -> dict[str, Any]:
        """Verified (or ``every``: several servers of one key, a learner per policy) queries go to
        every matching queryable, unconsolidated: a rogue one must not hide the real answer."""
        if not every and (not self.verify_repliers or self.keys.replier_role(key) is None):
            return {}
        return {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}

    def query_all(
        self,
        key: str,
        msg: Any | None = None,
        timeout_s: float | None = None,
        every: bool = False,
        await_server: bool = False,
    ) -> Iterator[tuple[str, bytes]]:
        """Raw ``(key, payload)`` of every reply to a query (for fan-in queries such as status);
        with ``verify_repliers``, only replies from the role that serves ``key``. ``every``: ask
        every matching queryable, whatever Zenoh's default target would pick.

        Zenoh ends a query at once when no queryable matches its key, e.g. a service that has
        just started and whose declaration has not reached this session yet (its liveliness
        token may have: it is declared first). With ``await_server`` (for requests that expect
        an answer) a query that got no valid reply waits, up to its timeout, for a queryable to
        match and is sent once more; a queryable that matched and sent no valid reply is not
        asked twice."""
        payload = codec.encode(msg) if msg is not None else None
        timeout = self.cfg.query_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        accept = self._accept(key)
        for attempt in range(2):
            answered = False
            for reply in self.session.get(
                key,
                payload=payload,
                timeout=max(0.01, deadline - time.monotonic()),
                **self._routing(key, every),
            ):
                if reply.ok is not None and accept(reply):
                    answered = True
                    yield str(reply.ok.key_expr), reply.ok.payload.to_bytes()
            if answered or attempt or not await_server or not self._await_queryable(key, deadline):
                return

    def query(
        self, key: str, msg: Any | None, expected: type[M], timeout_s: float | None = None
    ) -> M:
        """One query, the first valid reply decoded as ``expected``. Raises BusTimeout when
        nobody answers in time, RemoteError on an ``ErrorReply``, a MessageError when the reply
        does not decode. A service not declared yet is waited for (``query_all``'s
        ``await_server``)."""
        timeout = self.cfg.query_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        for _key, payload in self.query_all(key, msg, timeout, await_server=True):
            reply: M | ErrorReply = codec.decode(payload, (expected, ErrorReply))
            if isinstance(reply, ErrorReply):
                raise RemoteError(reply)
            return reply
        waited = time.monotonic() - t0
        raise BusTimeout(
            f"no reply on {key} within {timeout:.1f} s"
            + (
                ""
                if waited >= timeout - 0.05
                else f" (the query ended after {waited:.1f} s: nothing answered it)"
            )
        )

    def _await_queryable(self, key: str, deadline: float) -> bool:
        """After a query without a reply: True when no queryable matched ``key`` then and one
        matches before ``deadline`` (``time.monotonic()``; the query is worth sending again)."""
        querier = self.session.declare_querier(key)
        try:
            # zenoh 1.10's stub says matching_status is a bool; it is a MatchingStatus
            if querier.matching_status.matching:  # type: ignore[attr-defined]
                return False  # it was asked (or has just appeared: the caller's retry asks)
            while time.monotonic() < deadline and not self.session.is_closed():
                time.sleep(0.02)  # a poll of local routing state, no traffic
                if querier.matching_status.matching:  # type: ignore[attr-defined]
                    return True
            return False
        finally:
            querier.undeclare()

    def query_bytes_async(
        self, key: str, payload: bytes, expected: type[M], timeout_s: float | None = None
    ) -> PendingReply[M]:
        """Send a query whose payload is already encoded (e.g. spooled ``codec.encode`` bytes).

        Returns at once; ``result()`` of the returned :class:`PendingReply` blocks for the answer.
        Several may be in flight at once (pipelining). The payload is sent as is: the receiver
        validates it on decode like any other message.
        """
        timeout = self.cfg.query_timeout_s if timeout_s is None else timeout_s
        accept = self._accept(key)
        replies = self.session.get(key, payload=payload, timeout=timeout, **self._routing(key))
        return PendingReply(key, replies, expected, timeout, accept)

    def query_bytes(
        self, key: str, payload: bytes, expected: type[M], timeout_s: float | None = None
    ) -> M:
        """:meth:`query` with an already-encoded payload; raises as :meth:`query` does."""
        return self.query_bytes_async(key, payload, expected, timeout_s).result()

    # --- liveliness --------------------------------------------------------------------------
    def alive(self, timeout_s: float = 1.0) -> list[tuple[str, str]]:
        """``(role, id)`` of every process holding a liveliness token in this fleet."""
        out = []
        for reply in self.session.liveliness().get(self.keys.alive_all(), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    out.append(self.keys.parse_alive(str(reply.ok.key_expr)))
                except MessageError as exc:
                    self.count_error(exc.code, "liveliness", str(exc))
        return sorted(set(out))

    def on_liveliness(self, handler: Callable[[str, str, bool], None]) -> None:
        """``handler(role, id, alive)`` whenever a token appears or disappears (with history)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                role, node = self.keys.parse_alive(str(sample.key_expr))
            except MessageError as exc:
                self.count_error(exc.code, "liveliness", str(exc))
                return
            handler(role, node, sample.kind == zenoh.SampleKind.PUT)

        self._keep(
            self.session.liveliness().declare_subscriber(
                self.keys.alive_all(), on_sample, history=True
            )
        )
