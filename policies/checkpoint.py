"""Checkpoint format: ``<version>.safetensors`` (weights, normaliser stats) + ``<version>.json``.

The safetensors file is self-describing: its header metadata ``autoil`` holds the JSON of
everything needed to rebuild the policy (``policy``, ``algorithm``, ``spec``, ``config``,
``step``, ``parents``, ``metrics``, ``n_parameters``); its tensors are the (EMA) policy's state
dict, normaliser statistics included as ``normalizer.<key>__{scale,offset,min,max}``. The JSON
sidecar repeats that metadata and adds ``version``, ``sha256`` (of the .safetensors bytes) and
``size_bytes``. The version is derived from the bytes: ``<policy>-s<step>-<sha256[:12]>``.

Loading verifies the sha256, rebuilds the policy from ``config`` and ``spec``, installs the
statistics (missing ones are an error) and loads the weights strictly. ``check_spec`` compares a
checkpoint's spec with a cell's observation spec, action dim and action space. No pickle anywhere.

Every parser here raises only :class:`CheckpointError` on any bytes. A safetensors file that is
not a policy checkpoint is a :class:`NotACheckpoint` that says what it is: the learner's resumable
training state (``RUN/state/last.safetensors``, marked ``format = TRAINING_STATE_FORMAT`` in its
header metadata by :mod:`learner.state`) or a file without autoil's policy metadata; loading by
path then names the checkpoints to pass instead (``RUN/checkpoints/<version>.safetensors``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from bus.config import build, to_plain
from bus.errors import ConfigError
from bus.messages import PolicySpec, TensorSpec
from episodes.format import write_bytes_atomic
from policies.algorithms import ALGORITHMS, classes
from policies.checkpoint_header import (  # noqa: F401 - re-exported: the format's one API
    FORMAT,
    FORMAT_VERSION,
    META_KEY,
    TRAINING_STATE_FORMAT,
    CheckpointError,
    NotACheckpoint,
    safetensors_header,
)
from policies.checkpoint_header import header_meta as _header_meta
from policies.diffusion.policy import ALGORITHM, DiffusionPolicy


class ChecksumMismatch(CheckpointError):
    """The .safetensors bytes do not hash to the sha256 that the sidecar or announcement names."""


class SpecMismatch(CheckpointError):
    """The checkpoint's spec does not fit the cell; ``key`` names the mismatching entry."""

    def __init__(self, key: str, message: str):
        super().__init__(f"spec mismatch at {key!r}: {message}")
        self.key = key


@dataclass(frozen=True)
class CheckpointMeta:
    """What the sidecar says about one checkpoint."""

    policy: str
    version: str
    sha256: str
    size_bytes: int
    spec: PolicySpec
    config: Mapping[str, Any]
    step: int = 0
    parents: tuple[str, ...] = ()
    metrics: Mapping[str, float] = field(default_factory=dict)
    n_parameters: int = 0
    algorithm: str = ALGORITHM


def spec_to_json(spec: PolicySpec) -> dict[str, Any]:
    return {
        "obs": {k: {"shape": list(v.shape), "dtype": v.dtype} for k, v in spec.obs.items()},
        "action_dim": spec.action_dim,
        "n_obs_steps": spec.n_obs_steps,
        "horizon": spec.horizon,
        "n_action_steps": spec.n_action_steps,
        "algorithm": spec.algorithm,
        "action_space": spec.action_space,
    }


def spec_from_json(data: Mapping[str, Any]) -> PolicySpec:
    try:
        obs = {
            k: TensorSpec(tuple(int(n) for n in v["shape"]), str(v["dtype"]))
            for k, v in data["obs"].items()
        }
        return PolicySpec(
            obs=obs,
            action_space=str(data.get("action_space", "delta")),
            **{
                k: data[k]
                for k in ("action_dim", "n_obs_steps", "horizon", "n_action_steps", "algorithm")
            },
        )  # older checkpoints: delta actions
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
        raise CheckpointError(f"bad spec in checkpoint: {type(exc).__name__}: {exc}") from exc


def version_of(policy: str, step: int, sha256: str) -> str:
    return f"{policy}-s{step:07d}-{sha256[:12]}"


def checkpoint_bytes(
    policy: DiffusionPolicy,
    *,
    step: int,
    config: Mapping[str, Any],
    parents: Sequence[str] = (),
    metrics: Mapping[str, float] | None = None,
) -> bytes:
    """The .safetensors bytes of ``policy`` (any class of policies.algorithms; pass the EMA
    copy); ``config`` must hold ``policy``."""
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": policy.config.name,
        "algorithm": policy.ALGORITHM,
        "spec": spec_to_json(policy.spec),
        "config": {
            **to_plain(dict(config)),
            "policy": {"algorithm": policy.ALGORITHM, **to_plain(policy.config)},
        },
        "step": int(step),
        "parents": list(parents),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
        "n_parameters": sum(p.numel() for p in policy.model.parameters()),
        "n_parameters_total": sum(p.numel() for p in policy.parameters()),
    }
    tensors = {
        k: v.detach().to("cpu", copy=True).contiguous() for k, v in policy.state_dict().items()
    }
    return st_save(tensors, metadata={META_KEY: json.dumps(meta, sort_keys=True)})


def save_checkpoint(out_dir: Path, policy: DiffusionPolicy, **kwargs: Any) -> CheckpointMeta:
    """Write ``OUT/<version>.safetensors`` and ``OUT/<version>.json`` atomically; returns the meta.

    ``kwargs`` as for :func:`checkpoint_bytes`. The sidecar is written last: a checkpoint
    whose sidecar exists is complete.
    """
    blob = checkpoint_bytes(policy, **kwargs)
    meta = _meta_of(blob, hashlib.sha256(blob).hexdigest())
    out_dir = Path(out_dir)
    write_bytes_atomic(out_dir / f"{meta.version}.safetensors", blob)
    write_bytes_atomic(out_dir / f"{meta.version}.json", sidecar_json(meta).encode())
    return meta


def sidecar_json(meta: CheckpointMeta) -> str:
    return json.dumps(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "policy": meta.policy,
            "version": meta.version,
            "algorithm": meta.algorithm,
            "sha256": meta.sha256,
            "size_bytes": meta.size_bytes,
            "n_parameters": meta.n_parameters,
            "spec": spec_to_json(meta.spec),
            "config": to_plain(meta.config),
            "step": meta.step,
            "parents": list(meta.parents),
            "metrics": dict(meta.metrics),
        },
        indent=1,
        sort_keys=True,
    )


def _meta_of(blob: bytes, sha256: str) -> CheckpointMeta:
    m = _header_meta(blob)
    return CheckpointMeta(
        policy=m["policy"],
        version=version_of(m["policy"], m["step"], sha256),
        sha256=sha256,
        size_bytes=len(blob),
        spec=spec_from_json(m["spec"]),
        config=m["config"],
        step=m["step"],
        parents=tuple(m["parents"]),
        metrics=m["metrics"],
        n_parameters=m["n_parameters"],
        algorithm=m["algorithm"],
    )


def meta_of_bytes(blob: bytes) -> CheckpointMeta:
    """The metadata in a checkpoint blob's safetensors header (weights not loaded)."""
    return _meta_of(blob, hashlib.sha256(blob).hexdigest())


def load_bytes(
    blob: bytes, expected_sha256: str | None = None, device: str | torch.device = "cpu"
) -> tuple[DiffusionPolicy, CheckpointMeta]:
    """Policy (eval mode) and meta from .safetensors bytes; ChecksumMismatch when the hash
    differs."""
    sha = hashlib.sha256(blob).hexdigest()
    if expected_sha256 is not None and sha != expected_sha256:
        raise ChecksumMismatch(f"checkpoint sha256 {sha} != expected {expected_sha256}")
    meta = _meta_of(blob, sha)
    if meta.algorithm not in ALGORITHMS:
        raise CheckpointError(f"algorithm {meta.algorithm!r} is none of {', '.join(ALGORITHMS)}")
    config_cls, policy_cls = classes(meta.algorithm)
    try:
        table = {k: v for k, v in meta.config["policy"].items() if k != "algorithm"}
        config = build(config_cls, table, "policy")
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointError(f"bad policy config in checkpoint: {exc}") from exc
    try:
        policy = policy_cls(config, meta.spec)
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"checkpoint config and spec do not fit: {exc}") from exc
    try:
        tensors = st_load(blob)
    except SafetensorError as exc:
        raise CheckpointError(f"checkpoint tensors cannot be read: {exc}") from exc
    prefix = "normalizer."
    policy.normalizer.load_tensors(
        {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)},
        policy.normalized_keys,
    )
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"weights do not fit the policy: {exc}") from exc
    return policy.to(device).eval(), meta


def load_checkpoint(
    path: Path, device: str | torch.device = "cpu"
) -> tuple[DiffusionPolicy, CheckpointMeta]:
    """Load ``X.safetensors`` (or its ``X.json``); the sidecar's sha256 must match the bytes.

    CheckpointError in words on anything else: a missing file, the learner's training state or
    another safetensors file (:class:`NotACheckpoint`, naming the checkpoints to pass instead),
    a missing or malformed sidecar.
    """
    path = Path(path)
    weights, sidecar = path.with_suffix(".safetensors"), path.with_suffix(".json")
    try:
        blob = weights.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {weights}: {exc.strerror or exc}") from exc
    try:
        _header_meta(blob)
    except NotACheckpoint as exc:
        raise NotACheckpoint(exc.kind, f"{weights}: {exc}; {_instead(weights, exc.kind)}") from exc
    except CheckpointError as exc:
        raise CheckpointError(f"{weights}: {exc}") from exc
    try:
        expected = json.loads(sidecar.read_text())["sha256"]
    except OSError as exc:
        raise CheckpointError(
            f"cannot read the sidecar {sidecar} that the learner writes beside "
            f"{weights.name}: {exc.strerror or exc}"
        ) from exc
    except (ValueError, RecursionError) as exc:
        raise CheckpointError(f"sidecar {sidecar} is not JSON ({type(exc).__name__})") from exc
    except (KeyError, TypeError) as exc:
        raise CheckpointError(
            f"sidecar {sidecar} names no 'sha256' of the weights (not a checkpoint sidecar?)"
        ) from exc
    if not isinstance(expected, str):
        raise CheckpointError(f"sidecar {sidecar}: 'sha256' must be a hex string")
    return load_bytes(blob, expected, device)


def _instead(weights: Path, kind: str) -> str:
    """What to pass instead of ``weights``: the run's checkpoints, newest first, when found."""
    run = weights.parent.parent if kind == "training_state" else weights.parent
    found = sorted(
        (
            p
            for d in {run / "checkpoints", weights.parent / "checkpoints"}
            if d.is_dir()
            for p in d.glob("*.safetensors")
            if p.with_suffix(".json").exists()
        ),
        key=lambda p: p.stat().st_mtime,
        reverse=True,
    )
    if found:
        more = f" (or one of {len(found) - 1} older ones beside it)" if len(found) > 1 else ""
        return f"pass a policy checkpoint instead, e.g. the newest: {found[0]}{more}"
    return (
        f"pass a policy checkpoint instead: {run / 'checkpoints'}/<version>.safetensors "
        "(with its .json sidecar), as `autoil train` and the learner write them"
    )


def check_spec(
    spec: PolicySpec,
    obs_spec: Mapping[str, tuple[tuple[int, ...], str]],
    action_dim: int,
    action_space: str = "delta",
) -> None:
    """Raise SpecMismatch unless every key the policy reads is in ``obs_spec`` (key -> (shape,
    dtype name), as ``Cell.obs_spec`` gives it) with the same shape and dtype, and Da and the
    action space (``delta`` / ``absolute``, actors.sim.action_space) agree."""
    if spec.action_space != action_space:
        raise SpecMismatch(
            "action",
            f"policy outputs {spec.action_space} actions, the cell takes {action_space} ones",
        )
    for key, want in spec.obs.items():
        if key not in obs_spec:
            raise SpecMismatch(key, f"the cell has no such observation (it has {sorted(obs_spec)})")
        shape, dtype = obs_spec[key]
        if tuple(shape) != tuple(want.shape):
            raise SpecMismatch(key, f"policy expects shape {want.shape}, cell gives {tuple(shape)}")
        if str(dtype) != want.dtype:
            raise SpecMismatch(key, f"policy expects dtype {want.dtype}, cell gives {dtype}")
    if int(action_dim) != spec.action_dim:
        raise SpecMismatch(
            "action", f"policy outputs Da={spec.action_dim}, cell takes {action_dim}"
        )
