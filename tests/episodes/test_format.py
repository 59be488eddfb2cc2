"""The episode file format: round trips, the official MCAP reader, atomicity, hostile files."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from bus import codec
from bus.errors import MessageError, ValidationError
from bus.messages import EpisodeMeta, InitialState, StepBlock
from episodes.format import (
    Episode,
    EpisodeFileError,
    concat_blocks,
    episode_bytes,
    episode_from_bytes,
    read_episode,
    read_meta,
    write_episode,
)
from episodes.synthetic import synthetic_episode


def assert_same(a: Episode, b: Episode) -> None:
    assert a.meta == b.meta
    sa, sb = a.steps, b.steps
    assert np.array_equal(sa.t_ns, sb.t_ns) and sb.t_ns.dtype == np.int64
    assert np.array_equal(sa.actions, sb.actions) and sa.actions.dtype == sb.actions.dtype
    assert sorted(sa.obs) == sorted(sb.obs)
    for k in sa.obs:
        assert np.array_equal(sa.obs[k], sb.obs[k]) and sa.obs[k].dtype == sb.obs[k].dtype
    for x, y in ((sa.states, sb.states), (sa.rewards, sb.rewards)):
        assert (x is None) == (y is None) and (x is None or np.array_equal(x, y))
    assert (a.initial_state is None) == (b.initial_state is None)
    if a.initial_state is not None:
        assert codec.encode(a.initial_state) == codec.encode(b.initial_state)


def test_round_trip_with_images(tmp_path: Path) -> None:
    ep = synthetic_episode("ep-1", 30, images=("agentview_image",), image_hw=(8, 8), seed=3)
    n = write_episode(tmp_path / "ep-1.mcap", ep)
    assert n == (tmp_path / "ep-1.mcap").stat().st_size
    assert not list(tmp_path.glob("*.partial"))
    assert_same(ep, read_episode(tmp_path / "ep-1.mcap"))
    assert read_meta(tmp_path / "ep-1.mcap") == ep.meta
    assert episode_bytes(ep) == (tmp_path / "ep-1.mcap").read_bytes()  # deterministic


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_minimal_episode_and_compressions(tmp_path: Path, compression: str) -> None:
    meta = EpisodeMeta(episode_id="e", task="Lift", cell="c", source="human", n_steps=3)
    steps = StepBlock(t_ns=np.array([5, 5, 9]), actions=np.zeros((3, 2), np.float64), obs={})
    ep = Episode(meta, steps)
    write_episode(tmp_path / "e.mcap", ep, compression=compression)
    back = read_episode(tmp_path / "e.mcap")
    assert_same(ep, back)
    assert back.steps.states is None and back.initial_state is None


def test_zero_steps_keeps_shapes(tmp_path: Path) -> None:
    ep = synthetic_episode("empty", 0)
    write_episode(tmp_path / "x.mcap", ep)
    back = read_episode(tmp_path / "x.mcap")
    assert back.steps.n_steps == 0 and back.steps.obs["robot0_eef_pos"].shape == (0, 3)
    assert back.steps.actions.shape == (0, 7)


def test_official_reader_sees_the_documented_layout(tmp_path: Path) -> None:
    ep = synthetic_episode("ep-2", 4, seed=1, round=2)
    write_episode(tmp_path / "e.mcap", ep)
    with open(tmp_path / "e.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == [
            "/action",
            "/obs/robot0_eef_pos",
            "/obs/robot0_eef_quat",
            "/obs/robot0_gripper_qpos",
            "/reward",
            "/state",
        ]
        assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        (record,) = [m for m in reader.iter_metadata() if m.name == "episode"]
        md = record.metadata
        assert md["format_version"] == "1" and md["round"] == "2" and md["seed"] == "1"
        assert md["env_success"] == "true" and md["n_steps"] == "4"
        assert json.loads(md["extra"]) == {"note": "synthetic"}
        msgs = list(reader.iter_messages(topics=["/action"]))
        assert [m.log_time for _, _, m in msgs] == ep.steps.t_ns.tolist()
        (att,) = list(reader.iter_attachments())
        assert att.name == "initial_state"
        assert codec.decode(bytes(att.data), InitialState).seed == 1


def test_meta_none_values_round_trip(tmp_path: Path) -> None:
    ep = synthetic_episode("ep-3", 2)
    meta = dataclasses.replace(ep.meta, seed=None, env_success=None, control_hz=15.123456789)
    write_episode(tmp_path / "e.mcap", dataclasses.replace(ep, meta=meta))
    assert read_meta(tmp_path / "e.mcap") == meta


def test_write_rejects_inconsistent_episode(tmp_path: Path) -> None:
    ep = synthetic_episode("ep-4", 5)
    bad = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, n_steps=6))
    with pytest.raises(ValidationError):
        write_episode(tmp_path / "e.mcap", bad)
    assert not (tmp_path / "e.mcap").exists()


def test_concat_blocks() -> None:
    ep = synthetic_episode("ep-5", 10)
    s = ep.steps
    parts = [
        StepBlock(
            t_ns=s.t_ns[a:b],
            actions=s.actions[a:b],
            obs={k: v[a:b] for k, v in s.obs.items()},
            states=s.states[a:b],
            rewards=s.rewards[a:b],
        )
        for a, b in ((0, 3), (3, 3), (3, 10))
    ]
    whole = concat_blocks(parts)
    assert_same(ep, Episode(ep.meta, whole, ep.initial_state))
    with pytest.raises(ValidationError):
        concat_blocks([])
    other = StepBlock(t_ns=s.t_ns[:2], actions=s.actions[:2], obs={}, states=s.states[:2])
    with pytest.raises(ValidationError, match="observation keys"):
        concat_blocks([parts[0], other])
    wide = dataclasses.replace(parts[0], actions=np.zeros((3, 8), np.float32))
    with pytest.raises(ValidationError, match="actions"):
        concat_blocks([parts[0], wide])


def test_missing_and_garbage_files(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFileError):
        read_episode(tmp_path / "nope.mcap")
    (tmp_path / "g.mcap").write_bytes(os.urandom(5000))
    with pytest.raises(EpisodeFileError) as info:
        read_meta(tmp_path / "g.mcap")
    assert info.value.code == "episode_file" and isinstance(info.value, MessageError)
    with pytest.raises(EpisodeFileError):
        episode_from_bytes(b"")


_GOOD = episode_bytes(synthetic_episode("ep-h", 20, images=("cam",), image_hw=(4, 4)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=st.integers(0, len(_GOOD) - 1))
def test_truncated_file_raises_episode_file_error(cut: int) -> None:
    with pytest.raises(EpisodeFileError):
        episode_from_bytes(_GOOD[:cut])


@settings(max_examples=80, deadline=None)
@given(pos=st.integers(0, len(_GOOD) - 1), byte=st.integers(0, 255))
def test_corrupted_byte_never_raises_anything_else(pos: int, byte: int) -> None:
    data = bytearray(_GOOD)
    data[pos] = byte
    try:
        episode_from_bytes(bytes(data))
    except EpisodeFileError:
        pass


def test_fast_mcap_path_writes_the_same_bytes_as_the_public_api(monkeypatch) -> None:
    """The fast writer feeds mcap's chunk builder directly (private API of mcap 1.6): its output
    must equal what mcap's public ``add_message`` path writes, byte for byte."""
    from episodes import format as fmt
    from episodes.synthetic import synthetic_episode

    for n_steps, images in ((0, ()), (37, ()), (120, ("agentview",))):
        ep = synthetic_episode(f"fast-{n_steps}", n_steps, images=images)
        fast = fmt.episode_bytes(ep)
        monkeypatch.setattr(fmt, "_FAST_MCAP", False)
        slow = fmt.episode_bytes(ep)
        monkeypatch.setattr(fmt, "_FAST_MCAP", True)
        assert fast == slow
