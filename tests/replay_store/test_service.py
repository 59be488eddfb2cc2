"""The store over a real Zenoh session: ingest contract, listing, reading, tags, checkpoints."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import threading
import time

import numpy as np
import pytest

from bus.messages import EpisodeCommitted, EpisodeQuery, IngestAck, Tag
from bus.session import RemoteError
from episodes import store_client as sc
from episodes.format import read_episode
from episodes.synthetic import synthetic_episode


def wait_until(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_ingest_commit_list_fetch(store_factory) -> None:
    s = store_factory()
    seen: list[EpisodeCommitted] = []
    s.client.subscribe(
        s.client.keys.committed_all(), EpisodeCommitted, lambda _k, m: seen.append(m)
    )
    time.sleep(0.2)
    ep = synthetic_episode("ep-a", 25, images=("agentview_image",), image_hw=(8, 8), seed=1)
    ack = sc.send_episode(s.client, ep, steps_per_chunk=10)
    assert ack.status == "committed"
    path = s.root / "episodes" / "Lift" / "ep-a.mcap"
    assert read_episode(path).meta == ep.meta
    wait_until(lambda: len(seen) == 1)
    assert (
        seen[0].meta == ep.meta and seen[0].sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    )
    rows = sc.list_episodes(s.client)
    assert [r.episode_id for r in rows] == ["ep-a"] and rows[0].label is None
    back = sc.fetch_episode(s.client, "ep-a", chunk_bytes=1000)
    assert np.array_equal(back.steps.obs["agentview_image"], ep.steps.obs["agentview_image"])
    assert sc.send_episode(s.client, ep, steps_per_chunk=10).status == "committed"  # re-ack
    assert len(list((s.root / "episodes").rglob("*.mcap"))) == 1


def test_idempotent_chunks_and_conflicts(store_factory) -> None:
    s = store_factory()
    ep = synthetic_episode("ep-b", 20)
    c0, c1 = sc.episode_chunks(ep, 10)
    assert sc.send_chunk(s.client, c0, cell="cell-0").status == "stored"
    assert sc.send_chunk(s.client, c0, cell="cell-0").status == "duplicate"
    other = dataclasses.replace(c0, steps=dataclasses.replace(c0.steps, t_ns=c0.steps.t_ns + 1))
    ack = sc.send_chunk(s.client, other, cell="cell-0")
    assert ack.status == "rejected" and "different bytes" in ack.reason
    assert s.store_bus.errors_by_code["conflict"] == 1
    assert sc.send_chunk(s.client, c1, cell="cell-0").status == "committed"


def test_final_first_is_incomplete_then_commits(store_factory) -> None:
    s = store_factory()
    chunks = sc.episode_chunks(synthetic_episode("ep-c", 30), 10)
    ack = sc.send_chunk(s.client, chunks[2], cell="cell-0")
    assert ack.status == "incomplete" and ack.missing == (0, 1)
    assert sc.send_chunk(s.client, chunks[0], cell="cell-0").status == "stored"
    assert sc.send_chunk(s.client, chunks[1], cell="cell-0").status == "committed"
    assert sc.send_chunk(s.client, chunks[2], cell="cell-0").status == "committed"


def test_bad_episodes_are_rejected(store_factory) -> None:
    s = store_factory(max_chunk_bytes=20_000)
    ep = synthetic_episode("ep-d", 10)
    (final,) = sc.episode_chunks(ep, 10)  # a sender that lies about n_steps
    wrong_n = dataclasses.replace(final, meta=dataclasses.replace(ep.meta, n_steps=11))
    assert sc.send_chunk(s.client, wrong_n, cell="cell-0").status == "rejected"
    (chunk,) = sc.episode_chunks(synthetic_episode("ep-e", 10), 10)
    ack = s.client.query(s.client.keys.ingest("cell-0", "ep-other", 0), chunk, IngestAck)
    assert ack.status == "rejected" and "key" in ack.reason
    big = synthetic_episode("ep-f", 200, images=("cam",), image_hw=(16, 16))
    ack = sc.send_episode(s.client, big, steps_per_chunk=200)
    assert ack.status == "rejected" and "max_chunk_bytes" in ack.reason
    assert sc.list_episodes(s.client) == []


def test_memory_bound_answers_busy(store_factory) -> None:
    s = store_factory(max_pending_episodes=1)
    a0 = sc.episode_chunks(synthetic_episode("ep-g", 20), 10)[0]
    b0 = sc.episode_chunks(synthetic_episode("ep-h", 20), 10)[0]
    assert sc.send_chunk(s.client, a0, cell="cell-0").status == "stored"
    with pytest.raises(RemoteError) as info:
        sc.send_chunk(s.client, b0, cell="cell-0")
    assert info.value.code == "busy"
    assert (
        sc.send_episode(s.client, synthetic_episode("ep-g", 20), steps_per_chunk=10).status
        == "committed"
    )
    assert sc.send_chunk(s.client, b0, cell="cell-0").status == "stored"  # room again


def test_tags_recorded_and_filtered(store_factory) -> None:
    s = store_factory()
    for i in range(3):
        sc.send_episode(s.client, synthetic_episode(f"ep-{i}", 5, seed=i))
    keys = s.client.keys

    def tag(eid: str, label: str, detector: str) -> Tag:
        return Tag(
            episode_id=eid, label=label, score=1.0 if label == "success" else 0.0, detector=detector
        )  # type: ignore[arg-type]

    s.client.put(keys.tag("ep-0"), tag("ep-0", "failure", "env"))
    s.client.put(keys.tag("ep-0"), tag("ep-0", "success", "human"))
    s.client.put(keys.tag("ep-1"), tag("ep-1", "failure", "env"))
    s.client.put(keys.tag("ep-late"), tag("ep-late", "success", "env"))  # before its commit
    s.client.put(keys.tag("ep-2"), tag("ep-1", "success", "env"))  # key/body mismatch
    wait_until(lambda: s.service.tags_recorded == 4 and s.store_bus.errors_by_code["key_mismatch"])

    def label(lab: str) -> list[str]:
        return [r.episode_id for r in sc.list_episodes(s.client, EpisodeQuery(label=lab))]

    assert label("success") == ["ep-0"] and label("failure") == ["ep-1"]
    assert label("untagged") == ["ep-2"]
    sc.send_episode(s.client, synthetic_episode("ep-late", 5))
    assert label("success") == ["ep-0", "ep-late"]
    lines = (s.root / "tags.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[1])["detector"] == "human"
    assert sc.list_episodes(s.client, EpisodeQuery(limit=2)) == sc.list_episodes(s.client)[:4]
    assert len(sc.list_episodes(s.client, EpisodeQuery(limit=1), max_rows=2)) == 2


def safetensors_bytes(n_floats: int) -> bytes:
    header = json.dumps(
        {"w": {"dtype": "F32", "shape": [n_floats], "data_offsets": [0, 4 * n_floats]}}
    )
    raw = header.encode()
    return struct.pack("<Q", len(raw)) + raw + np.arange(n_floats, dtype=np.float32).tobytes()


def test_checkpoints_put_get_list(store_factory) -> None:
    s = store_factory()
    blob = safetensors_bytes(5000)
    assert (
        sc.put_checkpoint(s.client, "dp.v1", blob, '{"step": 3}', chunk_bytes=4096).detail
        == "stored"
    )
    assert sc.get_checkpoint(s.client, "dp.v1", chunk_bytes=3000) == blob
    assert (s.root / "checkpoints" / "dp" / "v1.json").read_text() == '{"step": 3}'
    assert sc.put_checkpoint(s.client, "dp.v1", blob, "{}").detail == "exists"
    with pytest.raises(RemoteError) as info:
        sc.put_checkpoint(s.client, "dp.v1", blob + b"x", "{}")
    assert info.value.code == "conflict"
    with pytest.raises(RemoteError) as info:
        sc.put_checkpoint(s.client, "dp.v2", b"not safetensors", "{}")
    assert info.value.code == "bad_request"
    assert [c["version"] for c in sc.list_checkpoints(s.client)] == ["v1"]
    with pytest.raises(RemoteError) as info:
        sc.get_checkpoint(s.client, "dp.v9")
    assert info.value.code == "not_found"


def test_concurrent_clients(store_factory) -> None:
    s = store_factory()
    acks: list[str] = []

    def worker(w: int) -> None:
        for i in range(5):
            acks.append(
                sc.send_episode(
                    s.client, synthetic_episode(f"w{w}-{i}", 12), steps_per_chunk=5
                ).status
            )

    threads = [threading.Thread(target=worker, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert acks == ["committed"] * 20
    assert len(sc.list_episodes(s.client)) == 20


def test_a_wildcard_cannot_reach_the_checkpoint_upload(store_factory) -> None:
    """``store/checkpoints/put`` answers its exact key only: a BlobPut on a wildcard that
    includes it (as a session with another role's credentials would try) stores nothing."""
    from bus import codec
    from bus.messages import BlobPut, ErrorReply

    s = store_factory()
    blob = safetensors_bytes(100)
    put = BlobPut(
        name="dp.v7",
        offset=0,
        data=blob,
        total_bytes=len(blob),
        sha256=hashlib.sha256(blob).hexdigest(),
        sidecar_json="{}",
    )
    k = s.client.keys
    for wild in (k.root + "/store/checkpoints/*", k.root + "/store/**", k.root + "/**"):
        replies = [
            codec.decode(p)
            for key, p in s.client.query_all(wild, put, every=True)
            if key == k.store_checkpoints("put")
        ]
        assert replies and all(
            isinstance(r, ErrorReply) and r.code == "key_mismatch" for r in replies
        ), (wild, replies)
    assert sc.list_checkpoints(s.client) == []
    assert not (s.root / "checkpoints" / "dp").exists()
    # the exact key still takes it
    assert sc.put_checkpoint(s.client, "dp.v7", blob, "{}").detail == "stored"


def test_one_cell_fills_only_its_own_share_of_the_pending_table(store_factory) -> None:
    """Issue 39: a cell's first chunks fill its own share (busy naming the per-cell limit) while
    another cell's episodes still commit; a chunk sent under another cell than its episode's
    earlier chunks, or a final chunk naming another cell than its key's, is rejected."""
    s = store_factory(max_pending_episodes_per_cell=3)
    for i in range(3):
        first = sc.episode_chunks(synthetic_episode(f"cell-0-f{i}", 4), 2)[0]
        assert sc.send_chunk(s.client, first, cell="cell-0").status == "stored"
    fourth = sc.episode_chunks(synthetic_episode("cell-0-f3", 4), 2)[0]
    with pytest.raises(RemoteError, match="max_pending_episodes_per_cell") as info:
        sc.send_chunk(s.client, fourth, cell="cell-0")
    assert info.value.code == "busy"
    other = dataclasses.replace(
        synthetic_episode("cell-1-a", 4),
        meta=dataclasses.replace(synthetic_episode("cell-1-a", 4).meta, cell="cell-1"),
    )
    assert sc.send_episode(s.client, other, steps_per_chunk=2).status == "committed"
    c0, c1 = sc.episode_chunks(synthetic_episode("cell-0-g", 4), 2)
    assert sc.send_chunk(s.client, c0, cell="cell-1").status == "stored"  # as cell-1's
    ack = sc.send_chunk(s.client, c1, cell="cell-0")  # ... then as cell-0's
    assert ack.status == "rejected" and "came as cell 'cell-1'" in ack.reason, ack
    ack = s.client.query(
        s.client.keys.ingest("cell-1", "cell-0-h", 0),
        sc.episode_chunks(synthetic_episode("cell-0-h", 2), 2)[0],
        IngestAck,
    )
    assert ack.status == "rejected" and "sent as cell 'cell-1'" in ack.reason, ack
