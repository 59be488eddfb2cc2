"""The transport's message cap (issue 39): Zenoh's ``transport/link/rx/max_message_size`` is
lowered from its 1 GiB default to the largest autoil message, on every session and in every
shipped config, and a message over it is dropped by the receiving transport."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import zenoh

from bus.config import BusConfig, free_port
from bus.messages import LARGEST_MESSAGE_BYTES
from bus.session import ZENOH_MAX_MESSAGE_BYTES, zenoh_config
from tests.conftest import REPO

KEY = "autoil/cap-test/telemetry/c0/x"


def _cap(zc: zenoh.Config) -> int:
    return int(json.loads(zc.get_json("transport/link/rx/max_message_size")))


def test_every_session_and_shipped_config_lowers_the_cap() -> None:
    assert LARGEST_MESSAGE_BYTES < ZENOH_MAX_MESSAGE_BYTES <= LARGEST_MESSAGE_BYTES + 2**20
    assert _cap(zenoh.Config()) == 2**30  # Zenoh's default, which the bus must not keep
    assert _cap(zenoh_config(BusConfig())) == ZENOH_MAX_MESSAGE_BYTES
    files = sorted((REPO / "broker_cfg").glob("*.json5"))
    assert len(files) >= 5
    for path in files:
        assert _cap(zenoh.Config.from_file(str(path))) == ZENOH_MAX_MESSAGE_BYTES, path.name
        # and a session built from the file keeps it
        cfg = BusConfig(zenoh_config=str(path), connect=("tcp/127.0.0.1:1",))
        assert _cap(zenoh_config(cfg)) == ZENOH_MAX_MESSAGE_BYTES, path.name


def _peer(endpoint: str, listen: bool) -> zenoh.Config:
    cfg = BusConfig(
        mode="peer",
        listen=(endpoint,) if listen else (),
        connect=() if listen else (endpoint,),
        fleet="cap-test",
    )
    return zenoh_config(cfg)


def test_a_message_over_the_cap_is_dropped_and_one_under_it_passes(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: list[int] = []
    arrived = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with arrived:
            got.append(len(sample.payload))
            arrived.notify_all()

    under = LARGEST_MESSAGE_BYTES - 2**20  # an episode chunk near its cap
    over = ZENOH_MAX_MESSAGE_BYTES + 2**20
    block = zenoh.CongestionControl.BLOCK  # as Bus.put: never dropped for congestion
    with zenoh.open(_peer(endpoint, True)) as rx, zenoh.open(_peer(endpoint, False)) as tx:
        rx.declare_subscriber(KEY, on_sample)
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:  # until the subscription reached tx
            tx.put(KEY, b"hello", congestion_control=block)
            with arrived:
                arrived.wait_for(lambda: bool(got), timeout=0.2)
        assert got, "no sample crossed the link"
        got.clear()
        for n in (under, over, 10):
            tx.put(KEY, bytes(n), congestion_control=block)
        with arrived:  # one reliable channel: the last one arrives after the others
            assert arrived.wait_for(lambda: 10 in got, timeout=60), got
        assert got == [under, 10], f"{got}: the {over}-byte message was not dropped"
