"""Fuzzing every decoder with generated hostile input (hypothesis; atheris where it installs):
structure-aware mutations of every message type, corrupted episode files, corrupted checkpoint
headers. Contract: a typed error or a valid value, never another exception, never a hang."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus import codec
from bus import messages as m
from bus.errors import MessageError
from episodes.format import EpisodeFileError, episode_bytes, episode_from_bytes
from episodes.synthetic import synthetic_episode
from policies.checkpoint import CheckpointError, meta_of_bytes
from replay_store.blobs import check_safetensors
from replay_store.errors import StoreError
from tests.bus import strategies as bst
from tests.conftest import REPO
from tests.faults.conftest import LONG
from tests.faults.hostile import flipped, mutated

HANG_S = 2.0
N = 3000 if LONG else 300
COUNTS: dict[str, int] = {}


def _count(what: str) -> None:
    COUNTS[what] = COUNTS.get(what, 0) + 1


def _timed(fn, *args):
    t0 = time.monotonic()
    try:
        return fn(*args)
    finally:
        assert time.monotonic() - t0 < HANG_S, f"{fn.__name__} took over {HANG_S} s (a hang)"


@settings(max_examples=N, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_every_message_decoder_structure_aware(data) -> None:
    cls = data.draw(st.sampled_from(m.MESSAGE_TYPES), label="type")
    msg = data.draw(bst.messages_of(cls), label="valid")
    raw = data.draw(mutated(codec.encode(msg)), label="mutated")
    _count("messages")
    try:
        out = _timed(codec.decode, raw, cls)
    except MessageError:
        return
    assert isinstance(out, cls)
    codec.encode(out)  # what decodes also re-encodes


EPISODE = episode_bytes(synthetic_episode("fz-1", 12, images=("agentview",), image_hw=(8, 8)))


@settings(max_examples=N // 3, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    st.lists(st.integers(0, len(EPISODE) - 1), min_size=1, max_size=8),
    st.lists(st.integers(0, 255), min_size=8, max_size=8),
    st.integers(0, len(EPISODE)),
)
def test_episode_file_decoder(pos: list[int], vals: list[int], cut: int) -> None:
    _count("episode files")
    data = flipped(EPISODE, pos, vals)[: max(cut, len(EPISODE) // 2) if cut % 2 else None]
    try:
        _timed(episode_from_bytes, data)
    except EpisodeFileError:
        pass


def _checkpoint_blob() -> bytes:
    from safetensors.numpy import save

    return save({"w": np.zeros(4, np.float32)}, metadata={"autoil": '{"format": "x"}'})


CKPT = _checkpoint_blob()


@settings(max_examples=N // 3, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    st.lists(st.integers(0, len(CKPT) - 1), min_size=1, max_size=6),
    st.lists(st.integers(0, 255), min_size=6, max_size=6),
    st.binary(max_size=64),
)
def test_checkpoint_header_decoders(pos: list[int], vals: list[int], tail: bytes) -> None:
    _count("checkpoint headers")
    data = flipped(CKPT, pos, vals) + tail
    try:
        _timed(meta_of_bytes, data)
    except CheckpointError:
        pass
    try:
        _timed(check_safetensors, data)
    except StoreError:
        pass


def test_zz_record_decoder_fuzzing(record) -> None:
    """Runs after the fuzz tests above (file order): records how many inputs they tried."""
    n = sum(COUNTS.values())
    if n == 0:
        pytest.skip("the fuzz tests did not run in this session")
    record(
        "fuzz",
        "hostile bytes into every decoder",
        f"hypothesis: {COUNTS.get('messages', 0)} structure-aware mutations (values replaced by "
        f"hostile ones, fields deleted/added) of valid messages of all {len(m.MESSAGE_TYPES)} "
        f"types; {COUNTS.get('episode files', 0)} corrupted/truncated MCAP episode files; "
        f"{COUNTS.get('checkpoint headers', 0)} corrupted checkpoint headers",
        f"0 crashes (only typed errors: MessageError / EpisodeFileError / CheckpointError / "
        f"StoreError), 0 hangs (each input under {HANG_S:.0f} s)",
        inputs=n,
    )


ATHERIS_HARNESS = REPO / "tests" / "faults" / "atheris_decoders.py"


def test_atheris_coverage_guided(record, tmp_path) -> None:
    pytest.importorskip("atheris", reason="atheris does not install on this platform")
    runs = 200_000 if LONG else 5_000  # make test: a smoke run; make test-faults: 200,000
    res = subprocess.run(
        [
            sys.executable,
            str(ATHERIS_HARNESS),
            f"-runs={runs}",
            f"-max_total_time={300 if LONG else 20}",
            "-timeout=5",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, AUTOIL_ATHERIS_CORPUS=str(tmp_path / "corpus")),
    )
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-3000:]
    done = re.findall(r"Done (\d+) runs", out)
    n = int(done[-1]) if done else runs
    cov = re.findall(r"cov: (\d+)", out)
    limit = re.search(r"baseline RSS (\d+) MB; -rss_limit_mb=(\d+)", out)
    assert limit, out[-3000:]  # the harness measured its own baseline (not the parent's peak)
    record(
        "fuzz",
        "coverage-guided fuzzing (atheris / libFuzzer)",
        "codec.decode (every type), episode_from_bytes, checkpoint header parser, seeded with "
        "valid encodings of every message",
        f"0 crashes, 0 timeouts (libFuzzer -timeout=5 s), 0 OOMs (RSS limit {limit[2]} MB = "
        f"the harness's own {limit[1]} MB + headroom); {cov[-1] if cov else '?'} coverage "
        "edges reached",
        inputs=n,
    )
