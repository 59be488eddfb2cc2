"""A different episode under an already-committed id is refused, and the actor's spool keeps it;
the same episode sent again (any chunking) is still acknowledged. Real store, real Zenoh on
loopback, the actor's real Deliverer and Spool."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from actors.delivery import Deliverer, DeliverySink
from actors.spool import Spool
from bus import codec
from episodes import store_client as sc
from episodes.format import Episode
from episodes.synthetic import synthetic_episode
from tests.conftest import wait_for


def with_action(ep: Episode, step: int) -> Episode:
    """``ep`` with one action changed (metadata, t_ns and everything else the same)."""
    actions = np.array(ep.steps.actions)
    actions[step] += 0.5
    return dataclasses.replace(ep, steps=dataclasses.replace(ep.steps, actions=actions))


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_conflicting_episode_is_refused_and_kept_in_the_spool(
    store_factory,
    tmp_path: Path,
) -> None:
    s = store_factory()
    committed = {
        eid: synthetic_episode(eid, 20, seed=i)
        for i, eid in enumerate(["ep-seed", "ep-mid", "ep-meta", "ep-same"])
    }
    for ep in committed.values():
        assert sc.send_episode(s.client, ep, steps_per_chunk=5).status == "committed"
    files = {eid: s.root / "episodes" / "Lift" / f"{eid}.mcap" for eid in committed}
    before = {eid: sha(p) for eid, p in files.items()}
    resent = {
        "ep-seed": synthetic_episode("ep-seed", 20, seed=9),  # differs from chunk 0 on
        "ep-mid": with_action(committed["ep-mid"], 12),  # only non-final chunk 2 differs
        "ep-meta": dataclasses.replace(  # only the final chunk's metadata differs
            committed["ep-meta"], meta=dataclasses.replace(committed["ep-meta"].meta, seed=77)
        ),
        "ep-same": committed["ep-same"],  # identical, chunked differently
    }
    chunks = {
        eid: sc.episode_chunks(ep, 7 if eid == "ep-same" else 5) for eid, ep in resent.items()
    }
    spool = Spool(tmp_path / "spool")
    deliverer = Deliverer(
        s.client, spool, timeout_s=5.0, backoff_initial_s=0.05, backoff_max_s=0.4, idle_poll_s=0.2
    )
    sink = DeliverySink(spool, deliverer)
    deliverer.start()
    try:
        for eid in resent:
            sink.submit(chunks[eid])
        wait_for(lambda: not spool.pending(), 60, "the spool to settle")
        stats = deliverer.stats()
    finally:
        deliverer.stop()
        spool.close()
    assert stats["rejected_episodes"] == 3 and stats["committed_episodes"] == 1, stats
    for eid in ("ep-seed", "ep-mid", "ep-meta"):
        kept = tmp_path / "spool" / "rejected" / eid
        reason = (kept / "reason.txt").read_text()
        assert reason.startswith("conflict:") and f"episode id {eid} is already committed" in reason
        assert "new episode id" in reason
        spooled = sorted(kept.glob("*.chunk"))  # every chunk, byte for byte as submitted
        assert [p.read_bytes() for p in spooled] == [codec.encode(c) for c in chunks[eid]]
    assert "chunk 2:" in (tmp_path / "spool" / "rejected" / "ep-mid" / "reason.txt").read_text()
    assert "metadata" in (tmp_path / "spool" / "rejected" / "ep-meta" / "reason.txt").read_text()
    assert not (tmp_path / "spool" / "rejected" / "ep-same").exists()  # acknowledged, deleted
    assert not list((tmp_path / "spool" / "episodes").iterdir())
    assert {eid: sha(p) for eid, p in files.items()} == before  # committed episodes untouched
    assert len(list((s.root / "episodes").rglob("*.mcap"))) == 4
    assert s.store_bus.errors_by_code["conflict"] >= 3  # pipelined chunks are each refused


def test_resend_acks_per_chunk(store_factory) -> None:
    """Chunks of a committed episode: the same data is ``duplicate`` (``committed`` for the final
    one), so a sender goes on to its final chunk and every chunk is compared."""
    s = store_factory()
    ep = synthetic_episode("ep-r", 15, seed=3)
    assert sc.send_episode(s.client, ep, steps_per_chunk=5).status == "committed"
    c0, c1, c2 = sc.episode_chunks(ep, 5)
    assert [sc.send_chunk(s.client, c, cell="cell-0").status for c in (c1, c0, c2)] == [
        "duplicate",
        "duplicate",
        "committed",
    ]
    bad = sc.episode_chunks(with_action(ep, 6), 5)[1]
    ack = sc.send_chunk(s.client, bad, cell="cell-0")
    assert ack.status == "rejected" and ack.reason.startswith("conflict:")
    assert (
        sc.send_chunk(s.client, c2, cell="cell-0").status == "committed"
    )  # the committed episode is intact
