"""Store-side faults with a real ``autoil store`` process and a real actor side (disk spool +
deliverer): disk full, a slow store, a bus partition (router killed and restarted), and
duplicated, reordered and replayed chunks. Every case: every acknowledged episode present
exactly once and readable, the services recover by themselves, the errors are in the logs."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.config import BusConfig
from bus.messages import IngestAck
from episodes import store_client as sc
from episodes.format import episode_bytes
from episodes.synthetic import synthetic_episode
from tests.conftest import free_port
from tests.faults.conftest import LONG
from tests.faults.fleet import (
    ActorSide,
    assert_exactly_once,
    log_text,
    start_router,
    start_store,
    wait_until,
)
from tests.replay_store.conftest import wait_for_store


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        proc.kill()
    proc.wait(10)


@pytest.fixture
def tmpfs(tmp_path: Path):
    """A 6 MiB tmpfs mounted for the test (root only; skips otherwise)."""
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_store_disk_full_then_freed(tmpfs: Path, tmp_path: Path, record) -> None:
    port = free_port()
    ep, fleet, log = f"tcp/127.0.0.1:{port}", f"full{port}", tmp_path / "store.log"
    root = tmpfs / "store"
    store = start_store(root, ep, fleet, log)
    actor = ActorSide(
        BusConfig(connect=(ep,), fleet=fleet, query_timeout_s=3), tmp_path / "spool", "a0"
    )
    try:
        wait_for_store(actor.bus, 20)
        n_before = 3
        for i in range(n_before):
            actor.submit(synthetic_episode(f"full-a-{i}", 20, seed=i))
        assert actor.wait_all_acked(30)
        filler = tmpfs / "filler"
        with open(filler, "wb") as f:  # fill the disk to the last byte
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        n_during = 12 if LONG else 6
        for i in range(n_during):
            actor.submit(synthetic_episode(f"full-b-{i}", 20, seed=100 + i))
        time.sleep(4.0)
        stuck = len(actor.spool.pending())
        assert stuck > 0, "episodes were acknowledged while the store's disk was full"
        assert store.poll() is None, "the store died on a full disk"
        filler.unlink()  # free the disk: nothing else is done by hand
        assert actor.wait_all_acked(60), actor.deliverer.stats()
        acked = actor.acked()
        present = assert_exactly_once(root, actor.episodes, acked)
        text = log_text(log)
        assert "No space left on device" in text or "database or disk is full" in text, text[-2000:]
        assert not list(root.rglob("*.partial"))
    finally:
        actor.close()
        _kill(store)
    record(
        "disk",
        "store disk full",
        f"store root on a 6 MiB tmpfs filled to the last byte while "
        f"{n_during} episodes arrived; then the filler file deleted",
        f"{stuck} episode(s) not acknowledged while full (store alive, 'No space left on device' "
        "logged, actor kept them spooled); all delivered once space was back",
        acked=len(acked),
        present=present,
    )


def test_slow_store_backpressure_reaches_the_actor(tmp_path: Path, record) -> None:
    port = free_port()
    ep, fleet, log = f"tcp/127.0.0.1:{port}", f"slow{port}", tmp_path / "store.log"
    root = tmp_path / "store"
    store = start_store(root, ep, fleet, log)
    # a spool that holds ~4 episodes: a store slower than the actor must stop collection
    one = len(episode_bytes(synthetic_episode("x", 20, images=("agentview",))))
    actor = ActorSide(
        BusConfig(connect=(ep,), fleet=fleet, query_timeout_s=3),
        tmp_path / "spool",
        "a0",
        spool_max_bytes=5 * one,
        timeout_s=1.0,
    )
    n = 40 if LONG else 16
    try:
        wait_for_store(actor.bus, 20)
        producer = actor.produce("slow", n, n_steps=20, images=("agentview",))
        t_end = time.monotonic() + (30 if LONG else 10)
        while time.monotonic() < t_end and producer.is_alive():  # the store runs 10% of the time
            os.kill(store.pid, signal.SIGSTOP)
            time.sleep(0.45)
            os.kill(store.pid, signal.SIGCONT)
            time.sleep(0.05)
        full_events, backlog = actor.spool_full, actor.max_backlog
        producer.join(120)
        assert not producer.is_alive()
        assert actor.wait_all_acked(60), actor.deliverer.stats()
        assert full_events > 0, "the actor never felt the slow store"
        acked = actor.acked()
        assert len(acked) == n
        present = assert_exactly_once(root, actor.episodes, acked)
    finally:
        actor.close()
        _kill(store)
    record(
        "backpressure",
        "slow store",
        f"store process SIGSTOPped 90% of the time (0.45 s of every "
        f"0.5 s) while an actor produced {n} image episodes into a 5-episode spool",
        f"backpressure reached the actor: spool full {full_events} time(s), backlog up to "
        f"{backlog} episode(s), the producer waited; nothing dropped",
        acked=len(acked),
        present=present,
    )


def test_bus_partition_router_killed_and_restarted(tmp_path: Path, record) -> None:
    port = free_port()
    ep, fleet = f"tcp/127.0.0.1:{port}", f"part{port}"
    root, rlog, slog = tmp_path / "store", tmp_path / "router.log", tmp_path / "store.log"
    router = start_router(ep, fleet, rlog)
    time.sleep(1.0)
    store = start_store(root, ep, fleet, slog, "--mode", "client", listen=False)
    cfg = BusConfig(mode="client", connect=(ep,), fleet=fleet, query_timeout_s=2)
    actor = None
    n, cut_s = (30, 10.0) if LONG else (12, 4.0)
    try:
        deadline = time.monotonic() + 20
        while actor is None:
            try:
                actor = ActorSide(cfg, tmp_path / "spool", "a0", timeout_s=1.0)
            except Exception:
                assert time.monotonic() < deadline
                time.sleep(0.3)
        wait_for_store(actor.bus, 20)
        producer = actor.produce("part", n, n_steps=20, period_s=0.1)
        wait_until(lambda: len(actor.acked()) >= 3, 30, "first acks")
        router.kill()  # the bus is cut: store and actor cannot reach each other
        router.wait(10)
        at_cut = len(actor.acked())
        time.sleep(cut_s)
        during = len(actor.acked()) - at_cut
        router = start_router(ep, fleet, rlog)
        producer.join(60)
        assert actor.wait_all_acked(90), actor.deliverer.stats()
        acked = actor.acked()
        assert len(acked) == n and store.poll() is None
        present = assert_exactly_once(root, actor.episodes, acked)
    finally:
        if actor is not None:
            actor.close()
        _kill(store)
        _kill(router)
    record(
        "partition",
        "bus partition (router down)",
        f"the only router (client-mode store and "
        f"actor) SIGKILLed for {cut_s:.0f} s mid-delivery of {n} episodes, then a new one started "
        "on the same port",
        f"{during} episode(s) acknowledged during the cut; both sides "
        "reconnected by themselves; the actor resent the rest from its spool",
        acked=len(acked),
        present=present,
    )


@settings(
    max_examples=60 if LONG else 12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_duplicated_reordered_replayed_chunks(store_factory, data, record_once) -> None:
    s = record_once.store(store_factory)
    k = record_once.next_id()
    eps = [
        synthetic_episode(
            f"dup-{k}-{j}", data.draw(st.integers(1, 30), label="n_steps"), seed=k * 10 + j
        )
        for j in range(data.draw(st.integers(1, 3)))
    ]
    chunks = [c for ep in eps for c in sc.episode_chunks(ep, data.draw(st.integers(1, 8)))]
    # every chunk sent 1..3 times, in an arbitrary interleaving of the episodes
    sends = [c for c in chunks for _ in range(data.draw(st.integers(1, 3)))]
    order = data.draw(st.permutations(range(len(sends))), label="order")
    acks: dict[str, list[IngestAck]] = {}
    for i in order:
        ack = sc.send_chunk(s.client, sends[i], timeout_s=5, cell="cell-0")
        assert ack.status in ("stored", "duplicate", "incomplete", "committed"), ack
        acks.setdefault(ack.episode_id, []).append(ack)
    for ep in eps:  # whichever chunk completed it got 'committed'
        if not any(a.status == "committed" for a in acks[ep.meta.episode_id]):
            pytest.fail(f"{ep.meta.episode_id} never committed: {acks[ep.meta.episode_id][-3:]}")
    # replays after the commit: the same chunks again (a re-send: "committed" for the final
    # chunk, "duplicate" before it), and a forged chunk of a committed id (refused, never acked)
    for c in random.Random(k).sample(chunks, min(4, len(chunks))):
        status = sc.send_chunk(s.client, c, timeout_s=5, cell="cell-0").status
        assert status == ("committed" if c.final else "duplicate"), (c.seq, c.final, status)
    forged = sc.episode_chunks(synthetic_episode(eps[0].meta.episode_id, 5, seed=999), 5)[0]
    ack = sc.send_chunk(s.client, forged, timeout_s=5, cell="cell-0")
    assert ack.status == "rejected" and ack.reason.startswith("conflict:"), ack
    ids = {ep.meta.episode_id for ep in eps}
    record_once.add(len(sends) + 5, ids, {ep.meta.episode_id: ep for ep in eps})
    assert_exactly_once(s.root, record_once.episodes, record_once.ids)


class _Across:
    """State kept across hypothesis examples: one store, counts for the record."""

    def __init__(self) -> None:
        self.s = None
        self.n = 0
        self.sent = 0
        self.ids: set[str] = set()
        self.episodes: dict = {}

    def store(self, factory):
        if self.s is None:
            self.s = factory()
        return self.s

    def next_id(self) -> int:
        self.n += 1
        return self.n

    def add(self, sent: int, ids: set[str], episodes: dict) -> None:
        self.sent += sent
        self.ids |= ids
        self.episodes.update(episodes)


@pytest.fixture
def record_once(record):
    across = _Across()
    yield across
    present = assert_exactly_once(across.s.root, across.episodes, across.ids)
    record(
        "delivery",
        "duplicated, reordered and replayed chunks",
        f"{across.n} generated cases (hypothesis): 1-3 episodes of 1-30 steps split into 1-8 "
        "step chunks, each chunk sent 1-3 times in a random interleaving; after the commit 4 "
        "chunks replayed and a forged chunk with a committed id sent",
        "every episode committed once; replays re-acked ('committed' on the final chunk, "
        "'duplicate' before it), the forgery refused ('rejected', conflict), files unchanged",
        acked=len(across.ids),
        present=present,
        inputs=across.sent,
    )
