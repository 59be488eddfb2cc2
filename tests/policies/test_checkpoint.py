"""Checkpoint format: round trip, tamper detection, spec checks, runtime adapter."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from policies.checkpoint import (
    CheckpointError,
    ChecksumMismatch,
    SpecMismatch,
    check_spec,
    load_bytes,
    load_checkpoint,
    save_checkpoint,
)
from policies.diffusion.normalizer import MissingStats
from policies.runtime import DiffusionRuntime
from tests.policies.tiny import SPEC, obs_batch, tiny_policy


@pytest.fixture
def saved(tmp_path):
    policy = tiny_policy().eval()
    meta = save_checkpoint(
        tmp_path,
        policy,
        step=7,
        config={"train": {"steps": 7}},
        parents=("p0",),
        metrics={"losses/train": 0.5},
    )
    return policy, meta, tmp_path / f"{meta.version}.safetensors"


def test_round_trip_is_bit_identical(saved):
    policy, meta, path = saved
    sidecar = json.loads(path.with_suffix(".json").read_text())
    for key in (
        "policy",
        "version",
        "sha256",
        "n_parameters",
        "spec",
        "config",
        "step",
        "parents",
        "metrics",
    ):
        assert key in sidecar
    assert sidecar["n_parameters"] == sum(p.numel() for p in policy.model.parameters())
    assert sidecar["spec"]["obs"]["object"] == {"shape": [10], "dtype": "float32"}
    assert meta.version.startswith("tiny-s0000007-") and meta.parents == ("p0",)
    loaded, meta2 = load_checkpoint(path)
    assert meta2 == meta
    obs = obs_batch(2)
    a = policy.predict_action(obs, torch.Generator().manual_seed(3))
    b = loaded.predict_action(obs, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert any(k.startswith("normalizer.action__") for k in st_load(path.read_bytes()))


def test_tampered_bytes_are_refused(saved):
    _, meta, path = saved
    blob = bytearray(path.read_bytes())
    blob[-3] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(ChecksumMismatch):
        load_checkpoint(path)
    with pytest.raises(ChecksumMismatch):
        load_bytes(bytes(blob), meta.sha256)


def test_missing_normaliser_stats_are_an_error(saved):
    _, _, path = saved
    blob = path.read_bytes()
    tensors = {k: v for k, v in st_load(blob).items() if not k.startswith("normalizer.action")}
    n = int.from_bytes(blob[:8], "little")
    metadata = json.loads(blob[8 : 8 + n])["__metadata__"]
    with pytest.raises(MissingStats):
        load_bytes(st_save(tensors, metadata=metadata))
    with pytest.raises(CheckpointError):
        load_bytes(b"not a checkpoint at all")


def test_spec_mismatch_names_the_key():
    good = {k: (v.shape, v.dtype) for k, v in SPEC.obs.items()}
    check_spec(SPEC, good | {"extra": ((1,), "float32")}, 7)
    with pytest.raises(SpecMismatch) as e:
        check_spec(SPEC, good | {"object": ((14,), "float32")}, 7)
    assert e.value.key == "object" and "(10,)" in str(e.value)
    with pytest.raises(SpecMismatch) as e:
        check_spec(SPEC, {"object": good["object"]}, 7)
    assert e.value.key == "robot0_eef_pos"
    with pytest.raises(SpecMismatch) as e:
        check_spec(SPEC, good | {"object": ((10,), "float64")}, 7)
    assert e.value.key == "object"
    with pytest.raises(SpecMismatch) as e:
        check_spec(SPEC, good, 6)
    assert e.value.key == "action"


def test_runtime_is_a_policy(saved):
    _, meta, path = saved
    rt = DiffusionRuntime.from_path(path, seed=5)
    rt2 = DiffusionRuntime.from_bytes(path.read_bytes(), meta.sha256, seed=5)
    assert rt.version == rt2.version == meta.version
    rng = np.random.default_rng(0)
    obs = [{k: rng.normal(size=v.shape).astype(np.float32) for k, v in SPEC.obs.items()}]
    a = rt.predict_action(obs)  # one observation: padded to To by repeating it
    assert a.shape == (8, 7) and a.dtype == np.float32
    assert np.array_equal(a, rt2.predict_action(obs * 2))
    rt.reset(seed=5)
    assert np.array_equal(a, rt.predict_action(obs))
