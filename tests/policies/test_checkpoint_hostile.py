"""Checkpoint headers that are hostile or simply not checkpoints: only CheckpointError, in words;
the learner's training state and other safetensors files are named for what they are (issue 17)."""

from __future__ import annotations

import copy
import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.numpy import save as np_save

from policies.checkpoint import (
    CheckpointError,
    NotACheckpoint,
    load_bytes,
    load_checkpoint,
    meta_of_bytes,
)
from replay_store.blobs import check_safetensors
from replay_store.errors import StoreError
from tests.policies.tiny import tiny_run

GOOD_META = {
    "format": "autoil-checkpoint",
    "format_version": 1,
    "policy": "p",
    "algorithm": "diffusion",
    "spec": {},
    "config": {},
    "step": 1,
    "parents": [],
    "metrics": {},
    "n_parameters": 0,
}


def raw_file(header: object, tail: bytes = b"") -> bytes:
    h = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<Q", len(h)) + h + tail


def with_meta(meta: object) -> bytes:
    return raw_file(
        {"__metadata__": {"autoil": meta if isinstance(meta, str) else json.dumps(meta)}}
    )


def without(key: str) -> dict:
    return {k: v for k, v in GOOD_META.items() if k != key}


@pytest.mark.parametrize(
    ("blob", "words"),
    [
        pytest.param(b"", "shorter than a header", id="empty"),
        pytest.param(struct.pack("<Q", 2**64 - 1) + b"{}", "runs past", id="header-length-u64-max"),
        pytest.param(
            raw_file(b"[" * 100_000 + b"]" * 100_000), "not JSON", id="header-nested-deep"
        ),
        pytest.param(raw_file(b"\xff\xfe"), "not JSON", id="header-not-utf8"),
        pytest.param(raw_file([1, 2]), "not a JSON object", id="header-a-list"),
        pytest.param(
            raw_file({"__metadata__": 5}), "without autoil's policy metadata", id="metadata-an-int"
        ),
        pytest.param(
            raw_file({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}, b"\0" * 4),
            "without autoil's policy metadata",
            id="foreign-safetensors",
        ),
        pytest.param(with_meta("not json"), "is not JSON", id="meta-not-json"),
        pytest.param(
            with_meta("[" * 100_000 + "]" * 100_000), "is not JSON", id="meta-nested-deep"
        ),
        pytest.param(with_meta([1]), "not a JSON object", id="meta-a-list"),
        pytest.param(with_meta({**GOOD_META, "format_version": 2}), "unsupported", id="meta-v2"),
        pytest.param(with_meta(without("policy")), "lacks 'policy'", id="meta-missing-policy"),
        pytest.param(with_meta(without("spec")), "lacks 'spec'", id="meta-missing-spec"),
        pytest.param(
            with_meta({**GOOD_META, "step": "7"}), "'step' must be int", id="meta-step-str"
        ),
        pytest.param(
            with_meta({**GOOD_META, "step": True}), "'step' must be int", id="meta-step-bool"
        ),
        pytest.param(
            with_meta({**GOOD_META, "step": -1}), "step must be >= 0", id="meta-step-negative"
        ),
        pytest.param(
            with_meta({**GOOD_META, "parents": 3}), "'parents' must be list", id="meta-parents-int"
        ),
        pytest.param(
            with_meta({**GOOD_META, "parents": [3]}), "parents strings", id="meta-parent-int"
        ),
        pytest.param(
            with_meta({**GOOD_META, "metrics": {"a": "x"}}), "numbers", id="meta-metric-str"
        ),
        pytest.param(
            with_meta({**GOOD_META, "spec": {"obs": {"a": {"shape": [1e309], "dtype": "f"}}}}),
            "bad spec",
            id="spec-dim-infinite",
        ),
        pytest.param(
            with_meta({**GOOD_META, "spec": {"obs": []}}), "bad spec", id="spec-obs-a-list"
        ),
    ],
)
def test_hostile_header_gives_checkpoint_error_in_words(blob: bytes, words: str) -> None:
    with pytest.raises(CheckpointError, match=words):
        meta_of_bytes(blob)
    with pytest.raises(CheckpointError, match=words):
        load_bytes(blob)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    key=st.sampled_from(sorted(GOOD_META)),
    value=st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.text(max_size=8),
        st.floats(),
        st.lists(st.integers(), max_size=3),
        st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
    ),
    drop=st.booleans(),
)
def test_any_metadata_field_value_gives_checkpoint_error_or_meta(key, value, drop) -> None:
    meta = copy.deepcopy(GOOD_META)
    if drop:
        del meta[key]
    else:
        meta[key] = value
    blob = with_meta(meta)
    try:
        meta_of_bytes(blob)
    except CheckpointError:
        pass
    try:
        check_safetensors(blob)
    except StoreError:
        pass


def test_store_header_check_refuses_deep_nesting() -> None:
    with pytest.raises(StoreError, match="not JSON"):
        check_safetensors(raw_file(b"[" * 100_000 + b"]" * 100_000))


@pytest.fixture
def run_dir(tmp_path):
    """A real tiny run: a checkpoint in RUN/checkpoints and the training state in RUN/state."""
    return tmp_path / "run", tiny_run(tmp_path / "run")


def test_training_state_is_named_and_the_checkpoint_suggested(run_dir) -> None:
    run, checkpoint = run_dir
    with pytest.raises(NotACheckpoint, match="resumable training state") as info:
        load_checkpoint(run / "state" / "last.safetensors")
    assert info.value.kind == "training_state" and str(checkpoint) in str(info.value)
    with pytest.raises(NotACheckpoint, match="training state"):
        meta_of_bytes((run / "state" / "last.safetensors").read_bytes())
    load_checkpoint(checkpoint)  # the suggestion loads


def test_training_state_without_the_marker_is_recognised_too(run_dir) -> None:
    """States written before the header marker: told apart by learner.state's tensor layout."""
    run, checkpoint = run_dir
    from safetensors.numpy import load as np_load

    path = run / "state" / "last.safetensors"
    path.write_bytes(np_save(np_load(path.read_bytes())))  # the same tensors, no metadata
    with pytest.raises(NotACheckpoint, match="resumable training state"):
        load_checkpoint(path)


def test_foreign_safetensors_and_sidecar_problems_are_named(run_dir, tmp_path) -> None:
    run, checkpoint = run_dir
    foreign = tmp_path / "other.safetensors"
    foreign.write_bytes(np_save({"w": np.zeros(3, np.float32)}))
    with pytest.raises(NotACheckpoint, match="without autoil's policy metadata") as info:
        load_checkpoint(foreign)
    assert "pass a policy checkpoint instead" in str(info.value)
    with pytest.raises(CheckpointError, match="cannot read checkpoint .*No such file"):
        load_checkpoint(tmp_path / "missing.safetensors")
    sidecar = checkpoint.with_suffix(".json")
    sidecar.write_text(json.dumps({"version": "x"}))
    with pytest.raises(CheckpointError, match="names no 'sha256'"):
        load_checkpoint(checkpoint)
    sidecar.write_text("{")
    with pytest.raises(CheckpointError, match="is not JSON"):
        load_checkpoint(checkpoint)
    sidecar.unlink()
    with pytest.raises(CheckpointError, match="cannot read the sidecar"):
        load_checkpoint(checkpoint)
