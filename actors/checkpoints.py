"""Hot-swapping learned policies: follow checkpoint announcements, fetch, verify, load, swap.

:class:`CheckpointFollower` is the actor's ``PolicySource`` for one policy name. It subscribes to
``Keys.checkpoint(policy)`` (and asks that key once at start, so a late joiner gets the latest
announcement), checks the announced spec against the cell *before* fetching, fetches the blob
from the store in chunks on its own thread, verifies its sha256 against the announcement, loads
it and checks the loaded spec again. Only then does :meth:`latest` offer it; the actor swaps it in
between episodes. Anything refused (spec mismatch, hash mismatch, unloadable) is logged with its
reason and counted, and the last good policy stays in use.

With ``pinned=VERSION`` the follower serves that one version only (the recipe conductor pins the
policy of each collection round): it fetches ``<policy>.<VERSION>`` from the store at start
(retrying until the store has it) and ignores announcements of other versions.

With a ``verifier`` (the learner's public key, :mod:`bus.signing`) only announcements signed by
the learner are accepted: an unsigned or tampered one is refused (counted in
``stats["bad_signature"]``, logged) *before* its version is marked seen, so a forged
announcement cannot shadow the real one. A pinned version is verified through the signed
announcement the learner stored in the checkpoint's sidecar (``store/checkpoints/list``); a
stored checkpoint without one is refused.

Replays: an announcement dated before the newest one this follower accepted is refused
(``stats["replayed"]``); with a ``ledger`` (:mod:`actors.announcements`, a file in the actor's
spool directory) that newest one survives restarts, so a restarted actor refuses the old signed
announcements that anyone can read from the store's checkpoint listing. One dated more than
``max_future_s`` ahead of this actor's clock (``actor.checkpoint_max_future_s``, 5 min by
default) is refused too (``stats["future"]``) and never becomes the newest, so a far-future one
cannot block every later one. A pinned version is the conductor's explicit request, not an
announcement: an older pinned version is not a replay, and pinning neither reads nor advances
the ledger.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from actors.announcements import AnnouncementLedger
from bus import codec
from bus.blobs import fetch_blob
from bus.errors import BusError, MessageError
from bus.messages import CheckpointAnnouncement, Ok
from bus.session import Bus
from bus.signing import SignatureError, Verifier

log = logging.getLogger("autoil.actor.checkpoints")

MAX_FUTURE_S = 300.0
"""Default clock skew allowed for an announcement's time ahead of this actor's clock (5 min)."""
MAX_SEEN_VERSIONS = 4096
"""Versions remembered for de-duplication (oldest forgotten first): a bounded set."""

Loader = Callable[[bytes, str], Any]
"""(blob, sha256) -> a Policy with ``version`` and ``check_cell(obs_spec, action_dim, space)``."""


def diffusion_loader(blob: bytes, sha256: str) -> Any:
    from policies.runtime import DiffusionRuntime  # torch loads only when a checkpoint does

    return DiffusionRuntime.from_bytes(blob, sha256)


class CheckpointFollower:
    """``autoil.core.PolicySource`` over the bus for one policy name."""

    def __init__(
        self,
        bus: Bus,
        policy: str,
        obs_spec: Mapping[str, tuple[tuple[int, ...], str]],
        action_dim: int,
        *,
        loader: Loader = diffusion_loader,
        fetch_timeout_s: float = 30.0,
        pinned: str | None = None,
        verifier: Verifier | None = None,
        action_space: str = "delta",
        ledger: AnnouncementLedger | None = None,
        max_future_s: float = MAX_FUTURE_S,
        clock_ns: Callable[[], int] = time.time_ns,
    ):
        """``ledger``: where the newest accepted announcement persists (None: in memory only);
        ``max_future_s``: how far an announcement's time may be ahead of ``clock_ns()``."""
        if not 0.0 < max_future_s < float("inf"):
            raise ValueError(f"max_future_s must be a positive number of seconds: {max_future_s}")
        self.bus, self.policy_name, self.pinned = bus, policy, pinned
        self.ledger, self.max_future_s, self.clock_ns = ledger, float(max_future_s), clock_ns
        self.obs_spec, self.action_dim = dict(obs_spec), int(action_dim)
        self.action_space = action_space
        self.loader, self.fetch_timeout_s = loader, fetch_timeout_s
        self.verifier = verifier
        self.stats = {
            "announcements": 0,
            "loaded": 0,
            "refused": 0,
            "errors": 0,
            "bad_signature": 0,
            "replayed": 0,
            "future": 0,
        }
        accepted = None if (ledger is None or pinned is not None) else ledger.newest(policy)
        self._newest_t = 0 if accepted is None else accepted.t_unix_ns
        """The newest announcement time accepted (across restarts with a ledger): older ones
        are replays."""
        self.last_error = ""
        self.refused = ""
        """Why the pinned version can never be served (unfit for this cell, unloadable, unsigned);
        empty while it may still arrive. The actor stops on it rather than wait forever."""
        self._ready: tuple[str, Any] | None = None
        self._ready_t = 0
        self._seen: collections.OrderedDict[str, None] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._todo: queue.Queue[CheckpointAnnouncement | None] = queue.Queue(maxsize=16)
        self._thread = threading.Thread(target=self._run, name="checkpoints", daemon=True)
        self._stopped = threading.Event()

    def start(self) -> None:
        if self.pinned is not None:
            threading.Thread(target=self._fetch_pinned, name="checkpoint-pin", daemon=True).start()
            return
        key = self.bus.keys.checkpoint(self.policy_name)
        self.bus.subscribe(key, CheckpointAnnouncement, lambda _k, ann: self._offer(ann))
        self._thread.start()
        try:  # a late joiner asks for the newest announcement
            for _key, payload in self.bus.query_all(key, None, timeout_s=2.0):
                self._offer(codec.decode(payload, CheckpointAnnouncement))
        except (BusError, MessageError) as exc:
            log.info("no current checkpoint announcement for %s yet: %s", self.policy_name, exc)

    def stop(self) -> None:
        self._stopped.set()
        self._todo.put(None)
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _fetch_pinned(self, retry_s: float = 2.0) -> None:
        name = f"{self.policy_name}.{self.pinned}"
        while not self._stopped.is_set():
            try:
                expected = self._pinned_sha256() if self.verifier is not None else None
                blob = fetch_blob(
                    self.bus,
                    self.bus.keys.store_checkpoints("get"),
                    name,
                    timeout_s=self.fetch_timeout_s,
                    expected_sha256=expected,
                )
                policy = self.loader(blob, hashlib.sha256(blob).hexdigest())
                policy.check_cell(self.obs_spec, self.action_dim, self.action_space)
            except SignatureError as exc:  # unsigned or forged: waiting will not fix it
                self.stats["refused"] += 1
                self.stats["bad_signature"] += 1
                self.last_error = self.refused = f"{name}: {exc}"
                log.error("pinned checkpoint %s refused: %s", name, exc)
                return
            except (BusError, MessageError) as exc:  # not stored (yet), or the store is away
                self.last_error = f"{name}: {exc}"
                self._stopped.wait(retry_s)
                continue
            except Exception as exc:  # unloadable or unfit: waiting will not fix it
                self.stats["errors"] += 1
                self.last_error = self.refused = f"{name}: {type(exc).__name__}: {exc}"
                log.error("pinned checkpoint %s refused: %s", name, self.last_error)
                return
            with self._lock:
                self._ready = (str(self.pinned), policy)
            self.stats["loaded"] += 1
            log.info("pinned checkpoint %s verified and ready", name)
            return

    def _pinned_sha256(self) -> str:
        """The sha256 the learner signed for the pinned version (from the store's listing).
        Raises BusError/MessageError while it is not stored, SignatureError when it is but its
        stored announcement is missing, forged or names another checkpoint."""
        assert self.verifier is not None
        reply = self.bus.query(
            self.bus.keys.store_checkpoints("list"), None, Ok, timeout_s=self.fetch_timeout_s
        )
        try:
            rows = [
                r
                for r in json.loads(reply.detail)
                if isinstance(r, dict)
                and (r.get("policy"), r.get("version")) == (self.policy_name, self.pinned)
            ]
        except ValueError as exc:
            raise BusError(f"unreadable checkpoint listing: {exc}") from exc
        if not rows:
            raise BusError(f"{self.policy_name}.{self.pinned} is not in the store (yet)")
        raw = rows[0].get("announcement") or ""
        if not raw:
            raise SignatureError(
                f"{self.policy_name}.{self.pinned}: stored without a signed announcement"
            )
        try:
            ann = codec.decode(bytes.fromhex(raw), CheckpointAnnouncement)
        except (ValueError, TypeError) as exc:
            raise SignatureError(
                f"{self.policy_name}.{self.pinned}: bad stored announcement: {exc}"
            ) from exc
        self.verifier.verify(ann, self.bus.cfg.fleet)
        if (ann.policy, ann.version) != (self.policy_name, self.pinned):
            raise SignatureError(
                f"the stored announcement names {ann.policy}/{ann.version}, "
                f"not {self.policy_name}/{self.pinned}"
            )
        return ann.sha256

    def latest(self) -> tuple[str, Any] | None:
        """(version, policy) of the newest verified checkpoint, or None; never blocks."""
        with self._lock:
            return self._ready

    def _offer(self, ann: CheckpointAnnouncement) -> None:
        if ann.policy != self.policy_name:
            return
        if self.verifier is not None:
            try:
                self.verifier.verify(ann, self.bus.cfg.fleet)
            except SignatureError as exc:  # before _seen: a forgery cannot shadow the real one
                self.stats["bad_signature"] += 1
                self._refuse(ann, str(exc))
                return
        ahead_s = (ann.t_unix_ns - self.clock_ns()) / 1e9
        if ahead_s > self.max_future_s:  # before _seen and _newest_t: it blocks nothing
            self.stats["future"] += 1
            self._refuse(
                ann,
                f"dated {ahead_s:.0f} s ahead of this actor's clock, beyond the allowed skew of "
                f"{self.max_future_s:g} s (actor.checkpoint_max_future_s)",
            )
            return
        with self._lock:
            if ann.version in self._seen:
                return
            replay = ann.t_unix_ns < self._newest_t  # signed, but older than one accepted before
            if not replay:
                self._newest_t = ann.t_unix_ns
                self._seen[ann.version] = None
                while len(self._seen) > MAX_SEEN_VERSIONS:
                    self._seen.popitem(last=False)
        if replay:
            self.stats["replayed"] += 1
            self._refuse(
                ann,
                "announced before the newest announcement this actor has accepted: a "
                "replay of an old one",
            )
            return
        if self.ledger is not None:
            try:
                self.ledger.record(ann)
            except OSError as exc:  # remembered in memory; a restart would forget it
                self.stats["errors"] += 1
                log.error("cannot persist checkpoint announcement %s: %s", ann.version, exc)
        self.stats["announcements"] += 1
        try:
            self._todo.put_nowait(ann)
        except queue.Full:
            self._refuse(ann, "too many announcements queued")

    def _refuse(self, ann: CheckpointAnnouncement, reason: str) -> None:
        self.stats["refused"] += 1
        self.last_error = f"{ann.version}: {reason}"
        log.error("refused checkpoint %s/%s: %s", ann.policy, ann.version, reason)

    def _run(self) -> None:
        while (ann := self._todo.get()) is not None:
            try:
                self._load(ann)
            except Exception as exc:  # a bad checkpoint must never take the actor down
                self.stats["errors"] += 1
                self._refuse(ann, f"{type(exc).__name__}: {exc}")

    def _load(self, ann: CheckpointAnnouncement) -> None:
        spec_problem = _spec_problem(ann, self.obs_spec, self.action_dim, self.action_space)
        if spec_problem:
            self._refuse(ann, spec_problem)
            return
        blob = fetch_blob(
            self.bus,
            self.bus.keys.store_checkpoints("get"),
            f"{ann.policy}.{ann.version}",
            timeout_s=self.fetch_timeout_s,
            expected_sha256=ann.sha256,
        )
        policy = self.loader(blob, ann.sha256)
        policy.check_cell(self.obs_spec, self.action_dim, self.action_space)
        with self._lock:  # announcements may arrive out of order: keep the newest
            if self._ready is None or ann.t_unix_ns >= self._ready_t:
                self._ready, self._ready_t = (ann.version, policy), ann.t_unix_ns
        self.stats["loaded"] += 1
        log.info("checkpoint %s/%s verified and ready (step %d)", ann.policy, ann.version, ann.step)


def _spec_problem(
    ann: CheckpointAnnouncement,
    obs_spec: Mapping[str, tuple[tuple[int, ...], str]],
    action_dim: int,
    action_space: str = "delta",
) -> str:
    """Why the announced spec does not fit the cell ("" when it does)."""
    if ann.spec.action_space != action_space:
        return f"announced {ann.spec.action_space} actions, the cell takes {action_space} ones"
    if ann.spec.action_dim != action_dim:
        return f"announced Da={ann.spec.action_dim}, the cell takes {action_dim}"
    for key, want in ann.spec.obs.items():
        if key not in obs_spec:
            return f"announced observation {key!r} is not produced by the cell"
        shape, dtype = obs_spec[key]
        if tuple(shape) != tuple(want.shape) or str(dtype) != want.dtype:
            return (
                f"{key!r}: announced {want.shape}/{want.dtype}, "
                f"the cell gives {tuple(shape)}/{dtype}"
            )
    return ""
