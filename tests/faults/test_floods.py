"""Hostile floods against real service processes (issue 39, memory amplification).

A router, ``autoil store``, ``autoil success``, ``autoil reset`` and the simulated robot driver
run as processes on loopback; one hostile client floods the keys they listen on with messages past
the transport's cap, past their type's cap, of the largest legal size, many small malformed ones
and small messages that expand when unpacked. Each service's peak RSS (``VmHWM``) must stay within
a bound that follows from the caps, and every service must still serve afterwards.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bus import codec
from bus.config import BusConfig, free_port
from bus.keys import Keys
from bus.messages import (
    EpisodeChunk,
    EpisodeList,
    EpisodeQuery,
    IngestAck,
    OperatorQueue,
    RobotActions,
    RobotObs,
    StepBlock,
    SuccessStatus,
)
from bus.session import Bus, zenoh_config
from episodes.chunks import split_episode
from episodes.synthetic import synthetic_episode
from tests.conftest import REPO
from tests.faults.conftest import LONG
from tests.faults.fleet import log_text, spawn, wait_log, wait_until

MiB = 2**20
FLEET = "flood"
CELL = "arm-0"
OVER_TRANSPORT = 70 * MiB
"""Past the transport's cap (68,157,440 bytes: the largest message, an EpisodeChunk of 64 MiB,
plus 1 MiB; tests/bus/test_transport_cap.py)."""
OVER_TYPE_CAP = 64 * MiB + 512 * 1024
"""Past the cap of every message type (the largest, ``EpisodeChunk.MAX_BYTES``, is 64 MiB), under
the transport's cap: what a hostile sender can still get through to a service."""
LEGAL_STEPS = 53 * MiB
"""Image bytes of the largest legal chunk (``CHUNK_BYTES``, 54 MiB, less its other arrays)."""
EXPANDING = (16 if LONG else 4) * MiB
"""A message of empty maps: unpacked whole, each byte becomes a 64-byte dict."""
N_BIG = 4 if LONG else 1
N_LEGAL = 8 if LONG else 4
N_SMALL = 20_000 if LONG else 1_500

CAP_MIB = 65
"""The transport's cap, MiB: no message a service receives is larger."""
GROWTH_MIB = {"store": 10 * CAP_MIB, "router": 7 * CAP_MIB}
GROWTH_MIB.update({name: 4 * CAP_MIB for name in ("success", "reset", "robot-driver")})
"""Most each service's peak RSS may grow under the flood, MiB, from the caps (measured on the
2-vCPU VM: store +437 short / +525 long, router +165, subscribers +100..+160; before issue 39's fix
the subscribers grew +380..+750 MiB on the short flood and the store took messages past 1 GiB).
Store: Zenoh reassembles a query (up to ~2x its size in its buffers) and its queryable holds at
most two (``bus.queries.QUEUED_QUERY_BYTES``) plus the one Zenoh's thread waits with; each of the
two ingest workers copies the payload and msgpack copies its bins; the pending chunk is kept:
<= 10 x the cap. Router: it reassembles a message up to its cap before it forwards or drops it,
on several links at once: <= 7 x the cap. Subscribers: one message at a time, up to the cap,
reassembled by Zenoh (~2x), refused unread past its type's cap (<= 16 MiB), Zenoh's 16 MiB
shared-memory pool, allocator slack: <= 4 x the cap."""


def _status_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def peak_mib(pid: int) -> float:
    return _status_kb(pid, "VmHWM") / 1024


def envelope_head(type_name: str) -> bytes:
    """The msgpack bytes of ``{"v": 1, "type": type_name, "body": `` (the body follows)."""
    name = type_name.encode()
    return b"\x83\xa1v\x01\xa4type" + bytes([0xA0 | len(name)]) + name + b"\xa4body"


def expanding(type_name: str, n_bytes: int) -> bytes:
    """An envelope of ``type_name`` whose body is lists of 4,096 empty maps, ``n_bytes`` long."""
    inner = b"\xdc" + (4096).to_bytes(2, "big") + b"\x80" * 4096
    k = n_bytes // len(inner)
    return envelope_head(type_name) + b"\xdd" + k.to_bytes(4, "big") + inner * k


def legal_max_chunk() -> EpisodeChunk:
    """A non-final chunk of the largest legal size: 53 MiB of camera frames in 50 steps."""
    n = 50
    frames = np.zeros((n, LEGAL_STEPS // (n * 3 * 512), 512, 3), np.uint8)
    steps = StepBlock(
        t_ns=np.arange(n, dtype=np.int64),
        actions=np.zeros((n, 7), np.float32),
        obs={"agentview_image": frames},
    )
    return EpisodeChunk(episode_id=f"{CELL}-flood-max", seq=0, final=False, steps=steps)


class Fleet:
    """The service processes and a client Bus of the fleet; ``procs[name].pid`` is measured."""

    def __init__(self, tmp: Path):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.logs = tmp / "logs"
        self.logs.mkdir()
        client = ("--mode", "client", "--connect", self.endpoint, "--fleet", FLEET)
        self.procs: dict[str, subprocess.Popen] = {}
        self.procs["router"] = spawn(
            self.logs / "router.log", "router", "--listen", self.endpoint, "--fleet", FLEET
        )
        wait_log(self.logs / "router.log", "listening on", 30)
        store = ("store", "--root", str(tmp / "store"), *client)
        self.procs["store"] = spawn(self.logs / "store.log", *store)
        self.procs["success"] = spawn(self.logs / "success.log", "success", *client)
        reset = ("reset", "--cell", CELL, "--accounting", str(tmp / "accounting.json"))
        self.procs["reset"] = spawn(self.logs / "reset.log", *reset, *client)
        with open(self.logs / "robot-driver.log", "ab") as f:
            self.procs["robot-driver"] = subprocess.Popen(
                [sys.executable, "-m", "actors.robot.sim_driver", "--cell", CELL, *client],
                cwd=REPO,
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        for name, text in (
            ("store", "serving"),
            ("success", "tagging"),
            ("reset", "serving"),
            ("robot-driver", "sim robot"),
        ):
            wait_log(self.logs / f"{name}.log", text, 60)
        self.bus = Bus(
            BusConfig(mode="client", connect=(self.endpoint,), fleet=FLEET, query_timeout_s=30),
            "flood-check",
            "c0",
        )
        self.keys = self.bus.keys

    def alive(self) -> None:
        for name, p in self.procs.items():
            assert p.poll() is None, f"{name} died: {log_text(self.logs / f'{name}.log')[-2000:]}"

    def close(self) -> None:
        self.bus.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Fleet]:
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


class Flooder:
    """A hostile client session: puts and queries raw bytes (its own sends are not capped)."""

    def __init__(self, endpoint: str):
        zc = zenoh_config(BusConfig(mode="client", connect=(endpoint,), fleet=FLEET))
        self.session = zenoh.open(zc)
        self.sent = 0

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent += 1

    def query(self, key: str, payload: bytes, timeout_s: float = 30.0) -> list[bytes]:
        """The replies to one query (none for one the transport dropped: its timeout)."""
        self.sent += 1
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def close(self) -> None:
        self.session.close()


def flood(fl: Flooder, keys: Keys, rng: random.Random) -> int:
    """Every hostile kind on every key the services listen on; returns how many queries past
    the transport's cap were answered (the transport should have dropped them all)."""
    answered = 0
    ingest = keys.ingest(CELL, f"{CELL}-flood", 0)
    events = {  # key -> the type its subscribers expect
        keys.tag(f"{CELL}-flood"): "Tag",
        keys.committed(f"{CELL}-flood"): "EpisodeCommitted",
        keys.robot_actions(CELL): "RobotActions",
        keys.robot_estop(CELL): "RobotEStop",
    }
    for _ in range(N_BIG):  # past the transport's cap: the router drops them
        answered += bool(fl.query(ingest, bytes(OVER_TRANSPORT), timeout_s=3))
        for key in events:
            fl.put(key, bytes(OVER_TRANSPORT))
    for _ in range(N_BIG):  # past the type's cap
        fl.query(ingest, b"\xc1" * OVER_TYPE_CAP)
        for key in events:
            fl.put(key, b"\xc1" * OVER_TYPE_CAP)
    legal = legal_max_chunk()
    legal_bytes = codec.encode(legal)
    # the largest legal chunk, N_LEGAL queries in flight at once (as a pipelining actor sends
    # them; a duplicate after the first): the ingest queue must not hold them all
    key = keys.ingest(CELL, legal.episode_id, 0)
    in_flight = [fl.session.get(key, payload=legal_bytes, timeout=60) for _ in range(N_LEGAL)]
    fl.sent += N_LEGAL
    for replies in in_flight:
        got = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        assert got and codec.decode(got[0], IngestAck).status in ("stored", "duplicate")
    for _ in range(2):  # small messages that expand when unpacked
        fl.query(ingest, expanding("EpisodeChunk", EXPANDING))
        for key, type_name in events.items():
            fl.put(key, expanding(type_name, EXPANDING))
    pending = []
    for i in range(N_SMALL):  # many small malformed ones
        junk = rng.randbytes(rng.randint(1, 200))
        if i % 4 == 0:
            pending.append(fl.session.get(ingest, payload=junk, timeout=30))
        else:
            fl.put(list(events)[i % len(events)], junk)
    for replies in pending:
        list(replies)
    return answered


def still_serves(f: Fleet, when: str) -> None:
    """Each service answers as it should (through the same router); ``when`` names the
    episode it ingests."""
    bus, keys = f.bus, f.keys
    ep = synthetic_episode(f"{CELL}-{when}", 12)
    ep = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, cell=CELL))  # the key's cell
    for chunk in split_episode(ep.meta, ep.steps, ep.initial_state, chunk_steps=5):
        ack = bus.query(keys.ingest(CELL, chunk.episode_id, chunk.seq), chunk, IngestAck)
        assert ack.status in ("stored", "committed"), ack
    assert ack.status == "committed"
    rows = bus.query(keys.store_episodes("list"), EpisodeQuery(), EpisodeList).rows
    assert f"{CELL}-{when}" in {r.episode_id for r in rows}
    status = [codec.decode(p, SuccessStatus) for _k, p in bus.query_all(keys.success_status_all())]
    assert status, "the success service did not answer its status query"
    queue = bus.query(keys.operator_queue(), None, OperatorQueue)
    assert queue.node_id
    obs: list[RobotObs] = []
    seen = threading.Event()

    def on_obs(_k: str, o: RobotObs) -> None:
        obs.append(o)
        if len(obs) >= 3:
            seen.set()

    bus.subscribe(keys.robot_obs(CELL), RobotObs, on_obs)  # one more per call: each sees all
    assert seen.wait(20), "the robot driver publishes no observations"
    t0 = obs[-1].t_ns
    bus.put(
        keys.robot_actions(CELL),
        RobotActions(
            cell=CELL,
            seq=1,
            actions=np.tile(np.array([1, 0, 0, 0, 0, 0, 1], np.float32), (2, 1)),
            t_ns=np.array([t0 + 1, t0 + 2], np.int64),
        ),
    )
    wait_until(
        lambda: float(obs[-1].obs["eef_pos"][0]) > 0.05,
        20,
        "the robot driver to apply a valid action chunk",
    )


def test_services_stay_bounded_under_hostile_floods(fleet: Fleet, record: Callable) -> None:
    rng = random.Random(int(os.environ.get("AUTOIL_FAULT_SEED", "39")))
    still_serves(fleet, "warm")  # warm: every path the flood takes has run once
    before = {name: peak_mib(p.pid) for name, p in fleet.procs.items()}
    fl = Flooder(fleet.endpoint)
    t0 = time.monotonic()
    try:
        answered = flood(fl, fleet.keys, rng)
    finally:
        fl.close()
    flood_s = time.monotonic() - t0
    fleet.alive()
    still_serves(fleet, "after-flood")
    fleet.alive()
    after = {name: peak_mib(p.pid) for name, p in fleet.procs.items()}
    growth = {name: after[name] - before[name] for name in after}
    figures = ", ".join(
        f"{name} {before[name]:.0f} -> {after[name]:.0f} MiB" for name in fleet.procs
    )
    print(f"peak RSS (VmHWM) before -> after the flood: {figures}")
    print(json.dumps({"before_mib": before, "after_mib": after, "flood_s": flood_s}))
    over = {n: f"+{g:.0f} MiB > +{GROWTH_MIB[n]}" for n, g in growth.items() if g > GROWTH_MIB[n]}
    problems = [f"peak RSS grew past its bound: {over} ({figures})"] if over else []
    if answered:
        problems.append(f"{answered} ingest queries past the transport's cap reached the store")
    assert not problems, "; ".join(problems)
    record(
        "memory",
        "hostile floods on every service's keys",
        f"{fl.sent} hostile messages in {flood_s:.0f} s from one client session through the "
        f"router: {N_BIG}x {OVER_TRANSPORT // MiB} MiB (past the transport cap) and "
        f"{N_BIG}x past the type caps on store ingest, tags, committed, robot actions and "
        f"e-stop; {N_LEGAL}x the largest legal chunk ({LEGAL_STEPS // MiB}"
        f" MiB of frames); 2x {EXPANDING // MiB} MiB of empty maps per key; {N_SMALL} small "
        "random payloads",
        f"peak RSS (VmHWM) before -> after: {figures}; every service alive and serving "
        "(an episode ingested and listed, success status and operator queue answered, the "
        "driver applied an action chunk)",
        inputs=fl.sent,
    )
