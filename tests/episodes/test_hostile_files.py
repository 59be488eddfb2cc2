"""Hostile episode files: channel shapes, message payloads and nesting that an attacker (or a
broken tool) writes into an otherwise valid MCAP file. ``episode_from_bytes`` answers only
EpisodeFileError, in words (issue 17)."""

from __future__ import annotations

import io
import json

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from episodes.format import ENCODING, PROFILE, EpisodeFileError, episode_from_bytes
from episodes.meta_record import RECORD_NAME, meta_to_record
from episodes.synthetic import synthetic_episode

META = synthetic_episode("hostile-1", 2).meta  # n_steps = 2


def mcap_file(dtype: str, shape: object, payloads: list[bytes], n_steps: int = 2) -> bytes:
    """An episode file whose ``/action`` channel claims ``dtype``/``shape`` and holds
    ``payloads`` (one message per step), with a valid ``episode`` record for ``n_steps``."""
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start(profile=PROFILE, library="test")
    cid = w.register_channel("/action", ENCODING, 0, {"dtype": dtype, "shape": json.dumps(shape)})
    for i, data in enumerate(payloads):
        w.add_message(cid, log_time=i, data=data, publish_time=i, sequence=i)
    meta = META if n_steps == META.n_steps else type(META)(**{**vars(META), "n_steps": n_steps})
    w.add_metadata(RECORD_NAME, meta_to_record(meta))
    w.finish()
    return buf.getvalue()


def step(dtype: str, shape: list, data: bytes) -> bytes:
    return msgpack.packb([dtype, shape, data], use_bin_type=True)


F4x7 = step("<f4", [7], b"\0" * 28)


def test_a_well_formed_file_of_this_builder_reads() -> None:
    ep = episode_from_bytes(mcap_file("<f4", [7], [F4x7, F4x7]))
    assert ep.steps.actions.shape == (2, 7)


@pytest.mark.parametrize(
    ("dtype", "shape", "payloads", "n_steps", "words"),
    [
        pytest.param("<f4", [2**63 - 1], [], 0, "exceeds", id="zero-steps-dim-int64-max"),
        pytest.param("<f4", [0, 2**64 - 1], [], 0, "exceeds", id="zero-steps-dim-uint64-max"),
        pytest.param("<f4", [2**40], [F4x7, F4x7], 2, "exceeds", id="dim-over-the-limit"),
        pytest.param("<f4", [-7], [F4x7, F4x7], 2, "bad per-step shape", id="negative-dim"),
        pytest.param("<f4", [True], [F4x7, F4x7], 2, "bad per-step shape", id="bool-dim"),
        pytest.param("<f4", [7.0], [F4x7, F4x7], 2, "bad per-step shape", id="float-dim"),
        pytest.param("<f4", [1] * 6, [F4x7, F4x7], 2, "bad per-step shape", id="too-many-dims"),
        pytest.param("<f4", "7", [F4x7, F4x7], 2, "bad per-step shape", id="shape-not-a-list"),
        pytest.param("|O", [7], [F4x7, F4x7], 2, "not allowed", id="object-dtype"),
        pytest.param(
            "<f4", [7], [F4x7], 2, "1 messages for 2 steps", id="fewer-messages-than-steps"
        ),
        pytest.param(
            "<f4", [7], [F4x7, step("<f4", [7], b"\0" * 27)], 2, "bytes", id="short-payload"
        ),
        pytest.param(
            "<f4", [7], [F4x7, step("<f4", [7], b"\0" * 32)], 2, "bytes per step", id="long-payload"
        ),
        pytest.param(
            "<f4",
            [7],
            [F4x7, step("<f8", [7], b"\0" * 56)],
            2,
            "channel says|per step",
            id="payload-of-another-dtype",
        ),
        pytest.param("<f4", [7], [F4x7, msgpack.packb({"a": 1})], 2, "", id="payload-a-map"),
        pytest.param("<f4", [7], [F4x7, msgpack.packb(7)], 2, "", id="payload-an-int"),
        pytest.param(
            "<f4", [7], [F4x7, b"\x91" * 100_000 + b"\x01"], 2, "", id="payload-nested-deep"
        ),
        pytest.param("<f4", [7], [F4x7, b"\xc1"], 2, "", id="payload-not-msgpack"),
    ],
)
def test_hostile_channel_or_payload(
    dtype: str, shape: object, payloads: list[bytes], n_steps: int, words: str
) -> None:
    with pytest.raises(EpisodeFileError, match=words or None):
        episode_from_bytes(mcap_file(dtype, shape, payloads, n_steps))


def test_deeply_nested_shape_json() -> None:
    with pytest.raises(EpisodeFileError):
        episode_from_bytes(mcap_file("<f4", json.loads("[" * 50 + "]" * 50), [F4x7, F4x7]))


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    shape=st.lists(
        st.integers(-(2**63), 2**64 - 1) | st.sampled_from([0, 1, 7, 2**63 - 1]), max_size=7
    ),
    n=st.integers(0, 3),
    data=st.binary(max_size=40),
)
def test_any_channel_shape_gives_episode_file_error_or_an_episode(shape, n, data) -> None:
    payloads = [step("<f4", shape, data)] * n
    try:
        ep = episode_from_bytes(mcap_file("<f4", shape, payloads, n))
    except EpisodeFileError:
        return
    assert ep.steps.actions.shape[0] == n
