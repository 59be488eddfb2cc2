"""``Bus.query`` and a service that is not declared yet (real Zenoh sessions on loopback).

Zenoh ends a query at once when no queryable matches its key. A client that asks a service right
after seeing it start (its liveliness token, declared first, can arrive before its queryables)
used to get an instant BusTimeout that said "within 30 s": the learner-service and kill tests'
rare "no reply" failures. The query now waits, up to its timeout, for a queryable to match.
"""

from __future__ import annotations

import threading
import time

import pytest

from bus.config import BusConfig
from bus.errors import BusTimeout
from bus.messages import Ok
from bus.session import Bus
from tests.conftest import free_port

KEY = "autoil/default/learner/train/x"


@pytest.fixture
def pair():
    """(client bus listening, server bus connected to it)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    client = Bus(BusConfig(listen=(ep,)), "test", "client")
    server = Bus(BusConfig(connect=(ep,)), "learner", "server")
    yield client, server
    server.close()
    client.close()


def test_a_query_before_the_service_is_declared_gets_its_answer(pair) -> None:
    client, server = pair
    asked = []

    def declare() -> None:
        server.queryable(KEY, None, lambda _k, _r: asked.append(1) or Ok(detail="trained"))

    later = threading.Timer(0.5, declare)  # the service declares after the client has asked
    later.start()
    try:
        t0 = time.monotonic()
        assert client.query(KEY, None, Ok, timeout_s=20).detail == "trained"
        assert 0.4 < time.monotonic() - t0 < 20 and asked == [1]
    finally:
        later.cancel()


def test_a_queryable_that_sends_no_reply_is_asked_once(pair) -> None:
    client, server = pair
    asked = []
    server.queryable(KEY, None, lambda _k, _r: asked.append(1))  # matches, answers nothing
    deadline = time.monotonic() + 20
    while not asked:  # until the declaration has reached the client: then it was asked
        with pytest.raises(BusTimeout):
            client.query(KEY, None, Ok, timeout_s=0.5)
        assert time.monotonic() < deadline, "the queryable never got the query"
    asked.clear()
    with pytest.raises(BusTimeout, match="nothing answered it"):
        client.query(KEY, None, Ok, timeout_s=10)
    assert asked == [1]


def test_nothing_declared_times_out_after_the_timeout(pair) -> None:
    client, _server = pair
    t0 = time.monotonic()
    with pytest.raises(BusTimeout, match="within 1.0 s"):
        client.query(KEY, None, Ok, timeout_s=1.0)
    assert time.monotonic() - t0 >= 0.95


def test_the_conductor_asks_a_learner_that_is_not_declared_yet(pair) -> None:
    """``autoil run`` asks the learners (query_all, every learner) right after their liveliness
    token showed up: the same race, the same wait."""
    from types import SimpleNamespace

    from autoil.recipe.stages import _ask_learners
    from bus.messages import TrainRequest, TrainResult

    client, server = pair
    req = TrainRequest(request_id="r-1", policy="dp", round=0)

    def declare() -> None:
        server.queryable(
            server.keys.train_request(),
            TrainRequest,
            lambda _k, r: TrainResult(request_id=r.request_id, ok=True),
        )

    later = threading.Timer(0.5, declare)
    later.start()
    try:
        assert _ask_learners(SimpleNamespace(bus=client), req).ok
    finally:
        later.cancel()
