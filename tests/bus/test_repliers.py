"""Authenticated replies: a query on a role's key accepts replies only from that role's sessions.

Real Zenoh sessions on loopback. The attack of issue 17: a session with another role declares a
queryable on the store's key and answers before (or instead of) the store with a forged reply. On
a secure fleet the router's ACL already refuses that queryable (tests/bus/test_acl_wildcards.py);
this is the second wall: the replier's Zenoh id must be one that answers ``heartbeat/store/*``,
which only the store's credential may declare there.
"""

from __future__ import annotations

import time

import pytest

from bus.config import BusConfig
from bus.errors import BusTimeout
from bus.keys import Keys
from bus.liveness import Heartbeat
from bus.messages import Ok
from bus.session import Bus, authenticates
from tests.conftest import free_port

FLEET = "replies"


def _bus(role: str, node: str, endpoint: str, *, listen: bool = False, verify: bool = True) -> Bus:
    cfg = BusConfig(
        fleet=FLEET,
        listen=(endpoint,) if listen else (),
        connect=() if listen else (endpoint,),
        verify_repliers=verify,
        query_timeout_s=3.0,
    )
    return Bus(cfg, role, node)


@pytest.fixture
def fleet():
    """(endpoint, opened buses): a listening peer first, every other bus connects to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened: list[Bus] = []
    beats: list[Heartbeat] = []

    def make(
        role: str, node: str, *, verify: bool = True, serves: str | None = None, answer: str = ""
    ) -> Bus:
        bus = _bus(role, node, endpoint, listen=not opened, verify=verify)
        opened.append(bus)
        beats.append(Heartbeat(bus))
        if serves is not None:
            bus.queryable(serves, None, lambda _k, _r: Ok(detail=answer))
        return bus

    yield make
    for hb in beats:
        hb.stop()
    for bus in reversed(opened):
        bus.close()


def _ask(bus: Bus, key: str, deadline_s: float = 20.0) -> Ok:
    """Ask until the fleet's sessions have met (a query right after opening may find no one)."""
    end = time.monotonic() + deadline_s
    while True:
        try:
            return bus.query(key, None, Ok, timeout_s=2.0)
        except BusTimeout:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def test_forged_reply_is_dropped_and_the_real_one_taken(fleet):
    key = Keys(FLEET).store_checkpoints("list")
    client = fleet("actor", "cell-1")
    fleet("store", "store-1", serves=key, answer="real")
    fleet("actor", "rogue", serves=key, answer="forged")  # an actor's session posing as the store
    deadline = time.monotonic() + 30  # until the rogue's reply has reached the client, too
    while True:  # whichever queryable answers first, only the store's reply counts
        assert _ask(client, key).detail == "real"
        if client.errors_by_code["forged_reply"] >= 1:
            break
        assert time.monotonic() < deadline, "the rogue's reply never arrived"


def test_a_rogue_alone_is_never_believed(fleet):
    key = Keys(FLEET).store_episodes("list")
    client = fleet("actor", "cell-1")
    fleet("actor", "rogue", serves=key, answer="forged")
    deadline = time.monotonic() + 20
    while not client.errors_by_code["forged_reply"]:  # the rogue has answered, and was dropped
        with pytest.raises(BusTimeout):
            client.query(key, None, Ok, timeout_s=1.0)
        assert time.monotonic() < deadline, "the rogue's reply never arrived"


def test_without_verification_the_rogue_gets_through(fleet):
    """What the check prevents: an unverified client takes the forged answer."""
    key = Keys(FLEET).store_checkpoints("list")
    client = fleet("actor", "cell-1", verify=False)
    fleet("actor", "rogue", serves=key, answer="forged")
    assert _ask(client, key).detail == "forged"


def test_replier_roles_of_the_keys():
    k = Keys("f")
    assert k.replier_role(k.ingest("cell-0", "ep-1", 0)) == "store"
    assert k.replier_role(k.store_episodes("read")) == "store"
    assert k.replier_role(k.store_checkpoints("get")) == "store"
    assert k.replier_role(k.train_request()) == "learner"
    assert k.replier_role(k.checkpoint("dp")) == "learner"
    assert k.replier_role(k.success_status_all()) == "success"
    assert k.replier_role(k.operator_queue()) == "reset"
    assert k.replier_role(k.heartbeats_all()) is None  # how the roles' sessions are learnt
    assert k.replier_role("autoil/other/store/episodes/list") is None
    assert k.replier_role(f"{k.root}/storefront/x") is None  # a prefix, not a substring


def test_auto_is_on_exactly_where_the_zenoh_config_authenticates():
    assert authenticates(BusConfig(zenoh_config="broker_cfg/lan-secure-client.json5"))
    assert authenticates(BusConfig(zenoh_config="broker_cfg/lan-secure-router.json5"))
    assert not authenticates(BusConfig(zenoh_config="broker_cfg/lan-client.json5"))
    assert not authenticates(BusConfig())
