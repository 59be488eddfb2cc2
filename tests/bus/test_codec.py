"""Round trips (property-based) and golden bytes for every bus message."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus import codec
from bus import messages as m
from tests.bus import samples
from tests.bus.strategies import equal, messages_of, step_blocks

SETTINGS = settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.TYPE)
def test_round_trip_every_message(cls: type) -> None:
    @SETTINGS
    @given(messages_of(cls))
    def check(msg: object) -> None:
        out = codec.decode(codec.encode(msg), cls)
        assert equal(out, msg)

    check()


@SETTINGS
@given(step_blocks(), st.data())
def test_final_chunk_round_trip(steps: m.StepBlock, data: st.DataObject) -> None:
    meta = data.draw(messages_of(m.EpisodeMeta))
    chunk = m.EpisodeChunk(episode_id=meta.episode_id, seq=3, final=True, steps=steps, meta=meta)
    assert equal(codec.decode(codec.encode(chunk)), chunk)


def test_every_message_type_has_a_golden_sample() -> None:
    assert {type(s) for s in samples.SAMPLES} == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("index", range(len(samples.SAMPLES)))
def test_golden_bytes(index: int) -> None:
    """Encoding is stable: a change of the wire format must be deliberate (bump SCHEMA)."""
    msg = samples.SAMPLES[index]
    golden = samples.golden_path(msg, index).read_bytes()
    assert codec.encode(msg) == golden, "wire format changed: bump SCHEMA and regenerate"
    assert equal(codec.decode(golden, type(msg)), msg)


def test_arrays_decode_zero_copy_and_read_only() -> None:
    img = np.random.default_rng(0).integers(0, 255, (3, 84, 84, 3), dtype=np.uint8)
    sb = m.StepBlock(t_ns=np.arange(3), actions=np.zeros((3, 7), np.float32), obs={"cam": img})
    out = codec.decode(codec.encode(sb), m.StepBlock)
    assert out.obs["cam"].dtype == np.uint8 and out.obs["cam"].shape == img.shape
    assert not out.obs["cam"].flags.writeable  # a view on the received bytes
    assert np.array_equal(out.obs["cam"], img)


def test_big_endian_and_non_contiguous_arrays_travel() -> None:
    a = np.arange(12, dtype=">f8").reshape(3, 4)[:, ::2]
    init = m.InitialState(task="Lift", flat_state=a[:, 0].copy())
    out = codec.decode(codec.encode(init), m.InitialState)
    assert out.flat_state.dtype == np.dtype("<f8")
    assert np.array_equal(out.flat_state, a[:, 0])


def test_decode_checks_expected_type() -> None:
    with pytest.raises(codec.SchemaError, match="expected Tag"):
        codec.decode(codec.encode(m.Ok()), m.Tag)
