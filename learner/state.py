"""Resumable training state without pickle: ``OUT/state/last.safetensors`` + ``last.json``.

Tensors: ``model.*`` (training weights), ``ema.*`` (EMA weights), ``optim.<i>.{exp_avg,
exp_avg_sq,step}`` (AdamW moments per parameter, in ``parameters()`` order), ``rng.torch``
(CPU generator state); header metadata ``format = policies.checkpoint.TRAINING_STATE_FORMAT``,
so a checkpoint loader handed this file by mistake says what it is. JSON: step, EMA step,
sampler rng state, the config hash it belongs to. Written atomically (the JSON last), so a crash
leaves the previous complete state. Not a policy checkpoint: those are ``OUT/checkpoints/``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save

from episodes.format import write_bytes_atomic
from policies.checkpoint_header import TRAINING_STATE_FORMAT

FORMAT_VERSION = "1"


def state_paths(out_dir: Path) -> tuple[Path, Path]:
    d = Path(out_dir) / "state"
    return d / "last.safetensors", d / "last.json"


def save_state(
    out_dir: Path,
    model: torch.nn.Module,
    ema_model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    info: dict[str, Any],
) -> None:
    tensors: dict[str, torch.Tensor] = {}
    for prefix, m in (("model.", model), ("ema.", ema_model)):
        tensors.update(
            {prefix + k: v.detach().cpu().clone().contiguous() for k, v in m.state_dict().items()}
        )
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for i, p in enumerate(params):
        for name, value in optimizer.state.get(p, {}).items():
            tensors[f"optim.{i}.{name}"] = torch.as_tensor(value).detach().cpu().clone()
    tensors["rng.torch"] = torch.get_rng_state()
    weights, meta = state_paths(out_dir)
    marker = {"format": TRAINING_STATE_FORMAT, "format_version": FORMAT_VERSION}
    write_bytes_atomic(weights, save(tensors, metadata=marker))
    write_bytes_atomic(meta, json.dumps(info, sort_keys=True).encode())


def load_state(
    out_dir: Path,
    model: torch.nn.Module,
    ema_model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
) -> dict[str, Any] | None:
    """Restore into the given objects; returns the JSON info, or None when there is no state."""
    weights, meta = state_paths(out_dir)
    if not meta.exists():
        return None
    info = json.loads(meta.read_text())
    tensors = load_file(str(weights))
    for prefix, m in (("model.", model), ("ema.", ema_model)):
        m.load_state_dict({k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)})
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for i, p in enumerate(params):
        entry = {
            k.rsplit(".", 1)[1]: v.to(p.device)
            for k, v in tensors.items()
            if k.startswith(f"optim.{i}.")
        }
        if entry:
            if "step" in entry:
                entry["step"] = entry["step"].cpu()
            optimizer.state[p] = entry
    torch.set_rng_state(tensors["rng.torch"])
    return info
