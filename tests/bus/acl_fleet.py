"""A secure fleet on loopback for the ACL tests, and the test's own statement of who may do what.

The router runs the shipped ``broker_cfg/lan-secure-router.json5`` as
``broker_cfg/make_fleet_secrets.py`` fills it in, in this process (a Python session in router
mode, as in tests/bus/test_broker_cfg.py); every role joins as a TLS client with its generated
credentials. The router's own session is the **witness**: it is not behind the ACL, so a
subscriber and a queryable on ``autoil/**`` there see every put and query that the router let in.

The tables below (``PUT``, ``QUERY``, ``SERVE``, ``RECEIVE``) are written from the design
(DESIGN.md's key table, bus/keys.py), not read from the config: they say which roles may do
what on each privileged key, so a test built on them fails when the config is opened up. The
``actor`` session is cell-0's own identity (there is no shared actor credential), so the victim
cell's keys are no actor role's here: tests/bus/test_acl_cells.py covers a cell's own keys.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bus.config import BusConfig
from bus.keys import Keys
from bus.session import Bus
from tests.conftest import REPO, free_port, wait_for  # noqa: F401 - wait_for re-exported

FLEET = "acl"
K = Keys(FLEET)
ROLES = ("actor", "store", "success", "reset", "learner", "operator", "viewer")
VICTIM_CELL = "cell-1"
"""The other cell: the attacking actor (cell-0) must not reach its channels."""
ATTACKER_CELL = "cell-0"
CELLS = (ATTACKER_CELL, VICTIM_CELL)
"""Cells with identities of their own (``make_fleet_secrets.py --cell``): user ``actor-CELL``."""


def ctl_key(role: str, name: str) -> str:
    """A control key ``role`` may use (its own heartbeat): a cell's identity has only its own
    cell's heartbeat key."""
    return K.heartbeat("actor", ATTACKER_CELL) if role == "actor" else K.heartbeat(role, name)


PUT: dict[str, set[str]] = {
    K.checkpoint("dp"): {"learner"},
    K.committed("ep-1"): {"store"},
    K.tag("ep-1"): {"success", "operator"},
    K.reset_plan(VICTIM_CELL): {"reset"},
    K.operator_request("req-1"): {"reset"},
    K.operator_resolution("req-1"): {"operator"},
    K.train_result("r-1"): {"learner"},
    K.robot_actions(VICTIM_CELL): set(),  # the victim cell's own identity only
    K.robot_estop(VICTIM_CELL): {"operator"},
    K.robot_estop_release(VICTIM_CELL): {"operator"},
    K.robot_obs(VICTIM_CELL): set(),
    K.success_alarms("s-0"): {"success"},
    K.heartbeat("store", "store-0"): {"store"},
    K.heartbeat("learner", "learner-0"): {"learner"},
}
"""Privileged key -> the roles that may publish on it."""

QUERY: dict[str, set[str]] = {
    K.store_checkpoints("put"): {"learner"},
    K.train_request(): {"operator"},
    K.ingest("cell-0", "ep-1", 0): {"actor"},
}
"""Privileged query key -> the roles that may send queries to it."""

SERVE: dict[str, set[str]] = {
    K.ingest("cell-0", "ep-1", 0): {"store"},
    K.store_episodes("list"): {"store"},
    K.store_episodes("read"): {"store"},
    K.store_checkpoints("put"): {"store"},
    K.store_checkpoints("get"): {"store"},
    K.store_checkpoints("list"): {"store"},
    K.checkpoint("dp"): {"learner"},
    K.train_request(): {"learner"},
    K.operator_queue(): {"reset"},
    K.success_status("s-0"): {"success"},
    K.heartbeat("store", "store-0"): {"store"},
}
"""Privileged queryable key -> the roles that may answer queries on it."""

RECEIVE: dict[str, set[str]] = {
    K.checkpoint("dp"): {"actor", "operator", "viewer"},
    K.committed("ep-1"): {"success", "reset", "learner", "operator", "viewer"},
    K.tag("ep-1"): {"store", "reset", "learner", "operator", "viewer"},
    K.reset_plan(VICTIM_CELL): {"operator", "viewer"},  # and the victim cell's own identity
    K.reset_result(VICTIM_CELL): {"reset", "operator", "viewer"},
    K.cell_status(VICTIM_CELL): {"reset", "operator", "viewer"},
    K.operator_request("req-1"): {"operator", "viewer"},
    K.operator_resolution("req-1"): {"reset", "operator", "viewer"},
    K.train_result("r-1"): {"operator", "viewer"},
    K.robot_actions(VICTIM_CELL): set(),
    K.robot_estop(VICTIM_CELL): {"operator", "viewer"},
    K.robot_estop_release(VICTIM_CELL): {"operator", "viewer"},
    K.robot_obs(VICTIM_CELL): set(),
    K.telemetry(VICTIM_CELL, "steps"): {"operator", "viewer"},
    K.success_alarms("s-0"): {"operator", "viewer"},
}
"""Key -> the roles whose subscribers may be handed its samples."""


def forms(key: str) -> list[str]:
    """``key`` and its wildcard forms: ``*`` at every level, ``**`` from every level,
    ``autoil/**``, an interior ``**``, and prefix/suffix ``$*`` forms of the last level."""
    parts = key.split("/")
    out = [key, "autoil/**", "/".join([parts[0], "*", *parts[2:]])]
    for i in range(1, len(parts)):
        out.append("/".join([*parts[:i], "*", *parts[i + 1 :]]))
        out.append("/".join([*parts[:i], "**"]))
    out.append("/".join([parts[0], "*", *["*"] * (len(parts) - 2)]))
    out.append("/".join([*parts[:2], "**", parts[-1]]))
    last = parts[-1]
    out.append("/".join([*parts[:-1], last[0] + "$*"]))
    out.append("/".join([*parts[:-1], "$*" + last[-1]]))
    return sorted({str(zenoh.KeyExpr(f)) for f in out})


def attack_forms(table: dict[str, set[str]], role: str) -> list[tuple[str, str]]:
    """(key, form) pairs that ``role`` must be refused: every form of a key it does not own,
    and the ``**`` forms (wider than any allow rule) of the keys it does own."""
    pairs = set()
    for key, owners in table.items():
        for f in forms(key):
            if role not in owners or "**" in f:
                pairs.add((key, f))
    return sorted(pairs)


class Recorder:
    """Thread-safe list of (tag, key, payload) from Zenoh callbacks."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, str, bytes]] = []

    def add(self, tag: str, key: str, payload: bytes) -> None:
        with self._lock:
            self.items.append((tag, key, payload))

    def sample(self, tag: str) -> Callable[[zenoh.Sample], None]:
        return lambda s: self.add(tag, str(s.key_expr), s.payload.to_bytes())

    def query(self, tag: str, reply: bytes | None = None) -> Callable[[zenoh.Query], None]:
        def on_query(q: zenoh.Query) -> None:
            self.add(tag, str(q.key_expr), q.payload.to_bytes() if q.payload else b"")
            if reply is not None:
                q.reply(q.key_expr, reply)

        return on_query

    def snapshot(self) -> list[tuple[str, str, bytes]]:
        with self._lock:
            return list(self.items)

    def has(self, pred: Callable[[tuple[str, str, bytes]], bool]) -> bool:
        return any(pred(x) for x in self.snapshot())


class SecureFleet:
    """The router (with its witness) and one client session per role, plus the victim cell."""

    def __init__(self, out: Path):
        self.out = out
        text = (out / "router.json5").read_text().replace("tls/0.0.0.0:", "tls/127.0.0.1:")
        (out / "router-loopback.json5").write_text(text)
        cfg = BusConfig(mode="router", zenoh_config=str(out / "router-loopback.json5"), fleet=FLEET)
        self.router = Bus(cfg, "router", "acl-r")
        self.witness = Recorder()
        self.router.session.declare_subscriber("autoil/**", self.witness.sample("put"))
        self.router.session.declare_queryable(
            "autoil/**", self.witness.query("query"), complete=False
        )
        self._declared: list[Any] = []
        self.buses: dict[str, Bus] = {}
        for role in ROLES:  # node id = role name; the actor: cell-0's identity (no shared one)
            user, node = (
                (f"actor-{ATTACKER_CELL}", ATTACKER_CELL) if role == "actor" else (role, role)
            )
            self.buses[role] = self.client(role, node, user=user)
        self.victim = self.client("actor", VICTIM_CELL, user=f"actor-{VICTIM_CELL}")
        """The victim cell's own session: the cell the attacking actor (``buses['actor']``,
        cell-0's identity) targets."""
        self.cells = {cell: self.client("actor", cell, user=f"actor-{cell}") for cell in CELLS}
        """One session per cell identity (user ``actor-CELL``), node id = the cell."""

    def subscribe(self, bus: Bus, key: str, cb: Callable[[zenoh.Sample], None]) -> None:
        """A raw subscriber of ``bus`` on ``key``, undeclared by :meth:`undeclare_all`."""
        self._declared.append(bus.session.declare_subscriber(key, cb))

    def serve(
        self, bus: Bus, key: str, cb: Callable[[zenoh.Query], None], *, complete: bool = True
    ) -> None:
        """A raw queryable of ``bus`` on ``key``, undeclared by :meth:`undeclare_all`."""
        self._declared.append(bus.session.declare_queryable(key, cb, complete=complete))

    def undeclare_all(self) -> None:
        """Undeclare what the test declared (their callback threads end with them)."""
        declared, self._declared = self._declared, []
        for entity in declared:
            entity.undeclare()

    def client(self, role: str, node: str, user: str | None = None) -> Bus:
        path = self.out / f"client-{user or role}.json5"
        return Bus(BusConfig(mode="client", zenoh_config=str(path), fleet=FLEET), role, node)

    def close(self) -> None:
        for bus in [self.victim, *self.buses.values(), *self.cells.values()]:
            bus.close()
        self.router.close()


def make_secrets(out: Path) -> int:
    """Run broker_cfg/make_fleet_secrets.py into ``out`` for a router on a free port."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make certificates")
    port = free_port()
    cells = [arg for cell in CELLS for arg in ("--cell", cell)]
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
            "--out",
            str(out),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            *cells,
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    return port


# --- fixtures and helpers of the ACL test modules (each module: its own router) -------------

TIMEOUT_S = 10.0
ALL = zenoh.QueryTarget.ALL


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureFleet]:
    out = tmp_path_factory.mktemp("acl-secrets")
    make_secrets(out)
    f = SecureFleet(out)
    try:
        yield f
    finally:
        f.close()


@pytest.fixture(autouse=True)
def undeclare_after(request: pytest.FixtureRequest) -> Iterator[None]:
    """What a test declared on the shared fleet goes with the test (conftest counts threads)."""
    yield
    if "fleet" in request.fixturenames:
        request.getfixturevalue("fleet").undeclare_all()


def drain(replies: zenoh.Handler) -> list[bytes]:
    """Every ok reply of a finished query (blocks until the query's final message)."""
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]


def witness_saw(fleet: SecureFleet, tag: str, payload: bytes) -> bool:
    return fleet.witness.has(lambda x: x[0] == tag and x[2] == payload)
