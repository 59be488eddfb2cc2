"""Bounded decoding (issue 39): every message type's cap applies before and while unpacking.

A message over its type's ``MAX_BYTES`` is refused unread; within the cap, msgpack unpacks with
limits from the type's caps, so a small message cannot expand into a large tree of objects.
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from bus import codec
from bus import messages as m
from bus.errors import DecodeError, LimitError, MessageError, ValidationError
from tests.bus import samples


def envelope(body: Any, type_: str, v: int = 1) -> bytes:
    return msgpack.packb({"v": v, "type": type_, "body": body}, use_bin_type=True)


def peak_bytes(fn: Callable[[], object]) -> int:
    """Peak bytes Python allocated while ``fn`` ran (its exception, if any, swallowed)."""
    tracemalloc.start()
    try:
        fn()
    except MessageError:
        pass
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return peak


def test_every_message_type_declares_its_caps() -> None:
    for cls in m.MESSAGE_TYPES:
        caps = codec.caps_of(cls)
        assert "MAX_BYTES" in vars(cls), f"{cls.__name__} declares no MAX_BYTES of its own"
        assert 1024 <= caps.max_bytes <= m.LARGEST_MESSAGE_BYTES
        assert caps.max_items >= 16
    assert m.LARGEST_MESSAGE_BYTES == m.EpisodeChunk.MAX_BYTES
    # every sample of every type fits its own caps
    for msg in samples.SAMPLES:
        assert len(codec.encode(msg)) <= type(msg).MAX_BYTES


def test_oversized_input_is_refused_before_unpacking() -> None:
    cap = m.Tag.MAX_BYTES
    # bytes that are no msgpack at all: only a check before unpacking calls them too large
    junk = b"\xc1" * (cap + 1)
    with pytest.raises(LimitError) as exc:
        codec.decode(junk, m.Tag)
    text = str(exc.value)
    assert "Tag" in text and str(cap + 1) in text and str(cap) in text
    # one byte less is unpacked (and is not msgpack)
    with pytest.raises(DecodeError):
        codec.decode(junk[:cap], m.Tag)


def test_the_cap_of_the_expected_types_applies() -> None:
    big_reason = {"code": "x", "message": "y" * (m.ErrorReply.MAX_BYTES + 10)}
    data = envelope(big_reason, "ErrorReply")
    # a caller expecting a larger type as well reads the envelope, then the type's own cap holds
    with pytest.raises(LimitError, match=r"ErrorReply\.MAX_BYTES"):
        codec.decode(data, (m.TrainResult, m.ErrorReply))
    with pytest.raises(LimitError, match=r"ErrorReply\.MAX_BYTES"):
        codec.decode(data)  # any type: the widest caps first, then ErrorReply's own


def test_a_small_message_cannot_expand_into_a_large_tree() -> None:
    # 60 kB of empty maps (1 byte each on the wire, ~64 bytes each as Python dicts): a Tag-sized
    # message that unpacked whole would cost ~4 MB before any schema check
    n = 60_000
    body = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    data = b"\x83\xa1v\x01\xa4type\xa3Tag\xa4body" + body
    assert len(data) < m.Tag.MAX_BYTES
    with pytest.raises(LimitError, match="Tag"):
        codec.decode(data, m.Tag)
    assert peak_bytes(lambda: codec.decode(data, m.Tag)) < 256 * 1024


def test_a_large_message_type_is_bounded_in_objects_too() -> None:
    # an EpisodeChunk may be 64 MiB of arrays, not 64 MiB of tiny objects: 2 MB of empty maps
    # in lists of 1,000 would be ~130 MB of dicts
    inner = b"\xdc" + (1000).to_bytes(2, "big") + b"\x80" * 1000
    body = b"\xdc" + (2000).to_bytes(2, "big") + inner * 2000
    data = b"\x83\xa1v\x01\xa4type\xacEpisodeChunk\xa4body" + body
    with pytest.raises(LimitError, match="entries"):
        codec.decode(data, m.EpisodeChunk)
    assert peak_bytes(lambda: codec.decode(data, m.EpisodeChunk)) < 1024 * 1024


def test_string_and_bin_headers_over_the_type_cap_are_refused() -> None:
    head = b"\x83\xa1v\x01\xa4type\xa3Tag\xa4body\x81\xa6reason"
    claim = (m.Tag.MAX_BYTES * 4).to_bytes(4, "big")
    # headers claiming more than a Tag may hold (the bytes after them are not even there):
    # refused without allocating what they claim
    for kind in (b"\xdb", b"\xc6"):  # str 32, bin 32
        data = head + kind + claim + b"x" * 10
        with pytest.raises(MessageError):
            codec.decode(data, m.Tag)
        assert peak_bytes(lambda: codec.decode(data, m.Tag)) < 64 * 1024  # noqa: B023


def test_encode_refuses_a_message_over_its_cap() -> None:
    tag = m.Tag(episode_id="e1", label="success", score=1.0, detector="d", reason="r" * 70_000)
    with pytest.raises(LimitError, match=r"Tag.*MAX_BYTES"):
        codec.encode(tag)


def test_the_largest_legitimate_pages_and_chunks_decode() -> None:
    # a full page of the store's list (EpisodeQuery.limit = 10,000 rows), its strings at length
    row = m.EpisodeRow(
        *("c" * 128, "t" * 128, "c" * 128, "autonomous", 0, "v" * 128, 200, True, 3, 1, 10),
        sha256="0" * 64,
        stages="s" * 256,
        collection="c" * 128,
        reset_target="r" * 128,
        trial="t" * 128,
        run_id="r" * 128,
    )
    page = m.EpisodeList(rows=(row,) * 10_000, total=10_000)
    assert len(codec.decode(codec.encode(page), m.EpisodeList).rows) == 10_000
    # a chunk's step block at CHUNK_BYTES, with the final chunk's metadata and initial state
    n = 50
    frames = np.zeros((n, (m.StepBlock.MAX_BYTES - 2**20) // (n * 3 * 512), 512, 3), np.uint8)
    chunk = m.EpisodeChunk(
        episode_id="e1",
        seq=0,
        final=True,
        steps=m.StepBlock(
            t_ns=np.arange(n), actions=np.zeros((n, 7), np.float32), obs={"cam": frames}
        ),
        meta=m.EpisodeMeta("e1", "Lift", "c0", "human", n, extra={"k": "v" * 4096}),
        initial_state=m.InitialState("Lift", np.zeros(71), model_xml="x" * (4 * 2**20)),
    )
    out = codec.decode(codec.encode(chunk), m.EpisodeChunk)
    assert out.steps.obs["cam"].shape == frames.shape


def test_arrays_still_decode_zero_copy() -> None:
    chunk = samples.SAMPLES[4]
    out = codec.decode(codec.encode(chunk), m.EpisodeChunk)
    for arr in out.steps.obs.values():
        assert isinstance(arr.base, bytes) or isinstance(arr.base.base, bytes)
        assert not arr.flags.writeable


# --- RobotActions and time arrays: compared as values, never by a wrapping difference ----------
def _actions(t_ns: np.ndarray) -> m.RobotActions:
    return m.RobotActions(cell="c0", seq=0, actions=np.zeros((len(t_ns), 2), np.float32), t_ns=t_ns)


@pytest.mark.parametrize(
    "t_ns",
    [
        np.array([30, 20, 10], np.uint64),  # np.diff wraps: 2**64 - 10 > 0
        np.array([10, 10], np.uint64),
        np.array([10, 5], np.int64),
        np.array([2**63, 2**63 + 1], np.uint64),  # past an int64 clock
        np.array([-5, 1], np.int64),
    ],
)
def test_robot_actions_refuse_non_increasing_or_out_of_range_times(t_ns: np.ndarray) -> None:
    with pytest.raises(ValidationError, match="t_ns"):
        _actions(t_ns)
    # and on the wire: the same bytes a hostile sender would build
    body = {
        "cell": "c0",
        "seq": 0,
        "actions": ["<f4", [len(t_ns), 2], b"\0" * (8 * len(t_ns))],
        "t_ns": [t_ns.dtype.str, [len(t_ns)], t_ns.tobytes()],
    }
    with pytest.raises(ValidationError, match="t_ns"):
        codec.decode(envelope(body, "RobotActions"), m.RobotActions)


def test_robot_actions_accept_increasing_uint64_times() -> None:
    out = _actions(np.array([1, 2, 2**62], np.uint64))
    assert out.t_ns.shape == (3,)
    with pytest.raises(ValidationError, match="obs_seq"):
        m.RobotActions(
            cell="c0",
            seq=0,
            actions=np.zeros((1, 2), np.float32),
            t_ns=np.array([1], np.int64),
            obs_seq=-1,
        )


def test_robot_obs_and_step_blocks_refuse_times_past_an_int64_clock() -> None:
    with pytest.raises(ValidationError, match="t_ns"):
        m.RobotObs(cell="c0", seq=0, t_ns=-1, obs={})
    with pytest.raises(ValidationError, match="t_ns"):
        m.RobotObs(cell="c0", seq=0, t_ns=2**63, obs={})
    with pytest.raises(ValidationError, match="t_ns"):
        m.StepBlock(t_ns=np.array([2**63], np.uint64), actions=np.zeros((1, 2), np.float32), obs={})
