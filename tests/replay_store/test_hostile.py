"""Bad input on every queryable and subscription, through raw Zenoh queries: the store answers
an ErrorReply (or a rejected ack), counts it, and keeps serving."""

from __future__ import annotations

import os
import time

import msgpack

from bus import codec
from bus.messages import ErrorReply, IngestAck, Tag
from episodes import store_client as sc
from episodes.synthetic import synthetic_episode


def raw_replies(bus, key: str, payload: bytes | None) -> list[bytes]:
    return [
        r.ok.payload.to_bytes()
        for r in bus.session.get(key, payload=payload, timeout=3.0)
        if r.ok is not None
    ]


def envelope(type_name: str, body: dict) -> bytes:
    """A hand-made envelope of the current schema version of ``type_name``."""
    from bus.messages import MESSAGE_TYPES

    version = next(t.SCHEMA for t in MESSAGE_TYPES if t.TYPE == type_name)
    return msgpack.packb({"v": version, "type": type_name, "body": body}, use_bin_type=True)


def error_code(replies: list[bytes]) -> str:
    assert len(replies) == 1, replies
    reply = codec.decode(replies[0], (ErrorReply, IngestAck))
    return reply.code if isinstance(reply, ErrorReply) else f"ack:{reply.status}"


def test_hostile_inputs_everywhere(store_factory) -> None:
    s = store_factory()
    k, c = s.client.keys, s.client
    # random bytes after 0xc1, the one byte msgpack never uses: always a decode error (plain
    # os.urandom(300) began with a huge array header now and then, a "limit" error instead)
    garbage = b"\xc1" + os.urandom(299)
    tag = codec.encode(Tag(episode_id="e", label="success", score=1.0, detector="env"))
    sha0 = "0" * 64
    put_dots = {"name": "..", "offset": 0, "data": b"", "total_bytes": 0, "sha256": sha0}
    put_nodot = {"name": "nodot", "offset": 0, "data": b"x", "total_bytes": 1, "sha256": sha0}
    bad_chunk = {"episode_id": "../x", "seq": 0, "final": False, "steps": {}}
    cases = [
        (k.ingest("cell-0", "ep-x", 0), garbage, "decode"),
        (k.ingest("cell-0", "ep-x", 0), tag, "schema"),
        (k.ingest("cell-0", "ep-x", 0), None, "schema"),
        (k.ingest("cell-0", "ep-x", 0), envelope("EpisodeChunk", bad_chunk), "schema"),
        (k.store_episodes("list"), garbage, "decode"),
        (k.store_episodes("list"), envelope("EpisodeQuery", {"task": "../x"}), "id"),
        (k.store_episodes("list"), envelope("EpisodeQuery", {"limit": 10**9}), "validation"),
        (k.store_episodes("read"), envelope("BlobRead", {"name": "a/**"}), "id"),
        (k.store_episodes("read"), envelope("BlobRead", {"name": "nope"}), "not_found"),
        (
            k.store_episodes("read"),
            envelope("BlobRead", {"name": "x", "length": 2**30}),
            "validation",
        ),
        (k.store_checkpoints("put"), garbage, "decode"),
        (k.store_checkpoints("put"), envelope("BlobPut", put_dots), "id"),
        (k.store_checkpoints("put"), envelope("BlobPut", put_nodot), "id"),
        (k.store_checkpoints("get"), envelope("BlobRead", {"name": "dp.v1"}), "not_found"),
        (k.store_checkpoints("get"), envelope("BlobRead", {"name": "dp"}), "id"),
    ]
    for key, payload, expected in cases:
        assert error_code(raw_replies(c, key, payload)) == expected, (key, expected)
    # wildcard query keys: nobody gets a reply, nothing crashes
    raw_replies(c, f"{k.root}/store/ingest/**", garbage)
    raw_replies(c, f"{k.root}/store/**", garbage)
    # garbage and mismatched tags on the subscription are counted, not recorded
    c.session.put(k.tag("ep-x"), garbage)
    c.session.put(k.tag("ep-x"), codec.encode(IngestAck(episode_id="e", seq=0, status="stored")))
    deadline = time.monotonic() + 3
    while s.store_bus.errors_by_code["schema"] < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    errors = s.store_bus.errors_by_code
    assert errors["decode"] >= 4 and errors["schema"] == 4 and errors["id"] == 5
    assert s.service.tags_recorded == 0
    # still serving
    assert sc.send_episode(c, synthetic_episode("ep-ok", 5)).status == "committed"
    assert not list((s.root / "episodes").rglob("*.partial"))
