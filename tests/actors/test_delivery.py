"""Deliverer over real Zenoh on loopback, against a small fake store (a real Bus queryable).

The fake store keeps what it is sent and answers like ``replay_store`` does: ``stored`` /
``duplicate`` per chunk, ``committed`` (also the re-ack after the commit), ``incomplete`` with the
missing seqs, ``rejected`` with a reason. Faults: dropped queries (no reply), lost chunks, a
lost ack after a commit, and a store that is not there yet.
"""

from __future__ import annotations

import collections
import functools
import random
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from actors.delivery import Deliverer, DeliverySink
from actors.spool import Spool, SpoolFull
from bus import codec
from bus.config import BusConfig, free_port
from bus.messages import EpisodeChunk, EpisodeMeta, IngestAck, InitialState, StepBlock
from bus.session import Bus
from episodes.chunks import split_episode as make_chunks

FAST = dict(timeout_s=0.5, backoff_initial_s=0.05, backoff_max_s=0.4, idle_poll_s=0.2)


def episode(episode_id: str, n_steps: int = 7, chunk_steps: int = 3) -> list[EpisodeChunk]:
    steps = StepBlock(
        t_ns=np.arange(n_steps, dtype=np.int64),
        actions=np.full((n_steps, 2), 0.5, dtype=np.float32),
        obs={"image": np.zeros((n_steps, 4, 4, 3), dtype=np.uint8)},
    )
    meta = EpisodeMeta(
        episode_id=episode_id, task="Lift", cell="cell-0", source="autonomous", n_steps=n_steps
    )
    return make_chunks(meta, steps, InitialState(task="Lift", flat_state=np.zeros(3)), chunk_steps)


class FakeStore:
    """The store's ingest contract on a real Bus; faults are set per test."""

    def __init__(
        self,
        bus: Bus,
        *,
        drop_first: int = 0,
        lose: tuple[tuple[str, int], ...] = (),
        lose_commit_ack: tuple[str, ...] = (),
        reject: tuple[str, ...] = (),
        hold_final: tuple[str, str] | None = None,
    ):
        """``drop_first``: queries left unanswered; ``lose``: (episode, seq) acked once but not
        kept; ``lose_commit_ack``: episodes whose first commit ack is not sent; ``hold_final``
        (a, b): episode a's final chunk is answered only once a chunk of episode b arrived (or
        after 5 s; ``held_until_b`` says which)."""
        self.drop_left, self.lose, self.reject = drop_first, set(lose), set(reject)
        self.lose_commit_ack = set(lose_commit_ack)
        self.chunks: dict[str, dict[int, bytes]] = collections.defaultdict(dict)
        self.commits: collections.Counter[str] = collections.Counter()
        self.queries = 0
        self._lock = threading.Lock()
        self.hold_final, self._b_arrived, self.held_until_b = hold_final, threading.Event(), None
        bus.queryable(bus.keys.ingest_all(), EpisodeChunk, self._on_chunk, workers=2)

    def _on_chunk(self, key: str, c: EpisodeChunk) -> IngestAck | None:
        if self.hold_final and c.episode_id == self.hold_final[1]:
            self._b_arrived.set()
        if self.hold_final and c.final and c.episode_id == self.hold_final[0]:
            self.held_until_b = self._b_arrived.wait(5.0)
        with self._lock:
            self.queries += 1
            if self.drop_left > 0:
                self.drop_left -= 1
                return None  # no reply: the deliverer times out
            ack = functools.partial(IngestAck, c.episode_id, c.seq)
            if c.episode_id in self.reject:
                return ack("rejected", reason="task not in this fleet")
            if self.commits[c.episode_id]:
                return ack("committed")
            if (c.episode_id, c.seq) in self.lose:
                self.lose.discard((c.episode_id, c.seq))
                return ack("stored")  # acked, then lost (e.g. store restarted before fsync)
            have = self.chunks[c.episode_id]
            status = "duplicate" if c.seq in have else "stored"
            have[c.seq] = codec.encode(c)
            if not c.final:
                return ack(status)
            missing = tuple(s for s in range(c.seq) if s not in have)
            if missing:
                return ack("incomplete", missing=missing)
            self.commits[c.episode_id] += 1
            if c.episode_id in self.lose_commit_ack:
                self.lose_commit_ack.discard(c.episode_id)
                return None  # committed, but the ack never arrives: the final is sent again
            return ack("committed")


@pytest.fixture
def net():
    """(actor bus listening on a free port, a function opening a store bus that connects)."""
    port = free_port()
    opened: list[Bus] = []

    def store_bus() -> Bus:
        opened.append(Bus(BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), "store", "store-0"))
        return opened[-1]

    actor = Bus(BusConfig(listen=(f"tcp/127.0.0.1:{port}",)), "actor", "cell-0")
    opened.append(actor)
    yield actor, store_bus
    for b in reversed(opened):
        b.close()


def test_delivers_through_drops_lost_chunks_and_lost_acks(tmp_path: Path, net) -> None:
    actor_bus, store_bus = net
    store = FakeStore(store_bus(), drop_first=3, lose=(("ep-a", 1),), lose_commit_ack=("ep-b",))
    eps = {name: episode(name) for name in ("ep-a", "ep-b", "ep-c")}
    with Spool(tmp_path) as spool:
        deliverer = Deliverer(actor_bus, spool, rng=random.Random(0), **FAST)
        sink = DeliverySink(spool, deliverer)
        deliverer.start()
        for chunks in eps.values():
            sink.submit(chunks)
        assert deliverer.wait_idle(20.0)
        stats = deliverer.stats()
        assert deliverer.stop() is True
    assert store.commits == {name: 1 for name in eps}  # each committed exactly once
    for name, chunks in eps.items():  # nothing lost, byte for byte
        assert store.chunks[name] == {c.seq: codec.encode(c) for c in chunks}
    assert stats["committed_episodes"] == 3 and stats["backlog_episodes"] == 0
    assert stats["retries"] >= 4 and stats["incomplete_acks"] == 1
    assert stats["rejected_episodes"] == 0 and stats["backlog_bytes"] == 0
    assert list((tmp_path / "episodes").iterdir()) == []


def test_the_next_episode_travels_while_the_store_commits_one(tmp_path: Path, net) -> None:
    """The final chunk's ack is settled after the next episode's chunks went out."""
    actor_bus, store_bus = net
    store = FakeStore(store_bus(), hold_final=("ep-a", "ep-b"))
    with Spool(tmp_path) as spool:
        for name in ("ep-a", "ep-b"):
            spool.append_episode(episode(name))
        deliverer = Deliverer(actor_bus, spool, rng=random.Random(0), **dict(FAST, timeout_s=10))
        deliverer.start()
        assert deliverer.wait_idle(20.0)
        assert deliverer.stop() is True
    assert store.held_until_b is True  # ep-b arrived while ep-a's final was unanswered
    assert store.commits == {"ep-a": 1, "ep-b": 1}


def test_rejected_episodes_are_kept_and_counted(tmp_path: Path, net) -> None:
    actor_bus, store_bus = net
    store = FakeStore(store_bus(), reject=("ep-bad",))
    with Spool(tmp_path) as spool:
        deliverer = Deliverer(actor_bus, spool, **FAST)
        sink = DeliverySink(spool, deliverer)
        deliverer.start()
        sink.submit(episode("ep-bad"))
        sink.submit(episode("ep-good"))
        assert deliverer.wait_idle(15.0)
        deliverer.stop()
        assert deliverer.stats()["rejected_episodes"] == 1
        assert spool.stats()["rejected_episodes"] == 1
    kept = tmp_path / "rejected" / "ep-bad"
    assert (kept / "reason.txt").read_text() == "task not in this fleet"
    assert sorted(p.name for p in kept.glob("*.chunk")) == [
        "000000.chunk",
        "000001.chunk",
        "000002.final.chunk",
    ]
    assert store.commits == {"ep-good": 1}


def test_store_absent_then_present_and_actor_restart(tmp_path: Path) -> None:
    """The actor connects to a store endpoint that nobody listens on yet, restarts, then the
    store comes up: the connecting peer session reaches it and the spool drains."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    eps = {name: episode(name) for name in ("ep-1", "ep-2", "ep-3")}
    actor_cfg = BusConfig(connect=(endpoint,))
    with Bus(actor_cfg, "actor", "cell-0") as actor_bus, Spool(tmp_path) as spool:
        deliverer = Deliverer(actor_bus, spool, **FAST)  # first actor life: no store anywhere
        sink = DeliverySink(spool, deliverer)
        deliverer.start()
        sink.submit(eps["ep-1"])
        sink.submit(eps["ep-2"])
        assert not deliverer.wait_idle(1.0)
        assert deliverer.stop() is False
        stats = deliverer.stats()
        assert stats["retries"] >= 2 and stats["backlog_episodes"] == 2
        assert not stats["store_reachable"] and "ep-1" in stats["last_error"]
    with Bus(actor_cfg, "actor", "cell-0") as actor_bus, Spool(tmp_path) as spool:
        deliverer = Deliverer(actor_bus, spool, **FAST)  # the restart: a new process, same disk
        sink = DeliverySink(spool, deliverer)
        deliverer.start()
        sink.submit(eps["ep-3"])
        time.sleep(0.5)
        with Bus(BusConfig(listen=(endpoint,)), "store", "store-0") as store_bus:
            store = FakeStore(store_bus)
            assert deliverer.wait_idle(20.0)
            assert deliverer.stop() is True
        assert deliverer.stats()["store_reachable"]
    assert store.commits == {name: 1 for name in eps}
    for name, chunks in eps.items():
        assert store.chunks[name] == {c.seq: codec.encode(c) for c in chunks}


def test_sink_raises_spool_full_and_checks_chunk_lists(tmp_path: Path, net) -> None:
    actor_bus, _ = net
    chunks = episode("ep-1")
    with Spool(tmp_path, max_bytes=100) as spool:
        sink = DeliverySink(spool, Deliverer(actor_bus, spool, **FAST))  # never started
        with pytest.raises(SpoolFull, match="--spool-max-bytes"):
            sink.submit(chunks)
        assert spool.size_bytes() == 0 and not (tmp_path / "episodes" / "ep-1").exists()
        for bad in ([], chunks[:-1], chunks[1:], chunks + episode("ep-2")):
            with pytest.raises(ValueError):
                sink.submit(bad)


def test_make_chunks_splits_steps() -> None:
    chunks = episode("ep-1", n_steps=7, chunk_steps=3)
    assert [(c.seq, c.final, c.steps.n_steps) for c in chunks] == [
        (0, False, 3),
        (1, False, 3),
        (2, True, 1),
    ]
    assert chunks[-1].meta is not None and chunks[-1].initial_state is not None
    assert chunks[0].meta is None and chunks[0].initial_state is None
    np.testing.assert_array_equal(np.concatenate([c.steps.t_ns for c in chunks]), np.arange(7))
    (empty,) = episode("ep-0", n_steps=0)
    assert empty.final and empty.seq == 0 and empty.steps.n_steps == 0
    with pytest.raises(ValueError, match="n_steps"):
        make_chunks(chunks[-1].meta, chunks[0].steps, None)
