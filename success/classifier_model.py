"""The success classifier: a tiny CNN over the last frames of one camera, and its file format.

Input: the last ``n_frames`` frames (To,H,W,3) uint8 of ``camera``, resized to ``image_hw`` and
stacked on channels -> (B, To*3, H, W) float in [0, 1]. Output: (B,) logits of success.

File: ``NAME.safetensors`` (weights; header metadata ``autoil_success`` = the sidecar's model
fields as JSON) + ``NAME.json`` (sidecar: camera, n_frames, image_hw, channels, threshold,
metrics, training config, ``sha256`` of the .safetensors bytes). Loading never unpickles:
safetensors only, and the sidecar's sha256 must match the weights.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from episodes.format import write_bytes_atomic

META_KEY = "autoil_success"


@dataclass(frozen=True)
class ClassifierSpec:
    """What the network sees and how its output is read."""

    camera: str = "agentview_image"
    n_frames: int = 2
    image_hw: tuple[int, int] = (64, 64)
    channels: tuple[int, int, int] = (16, 32, 32)
    threshold: float = 0.5
    """Decision threshold on the success probability (calibrated on validation data)."""
    metrics: dict[str, float] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)


class SuccessNet(nn.Module):
    """(B, To*3, H, W) float -> (B,) logits: three stride-2 conv blocks, then two linear layers."""

    def __init__(self, spec: ClassifierSpec):
        super().__init__()
        c1, c2, c3 = spec.channels
        self.conv = nn.Sequential(
            nn.Conv2d(3 * spec.n_frames, c1, 5, stride=2, padding=2),
            nn.GroupNorm(4, c1),
            nn.Mish(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.GroupNorm(8, c2),
            nn.Mish(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.GroupNorm(8, c3),
            nn.Mish(),
        )
        h, w = spec.image_hw
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(c3 * -(-h // 8) * -(-w // 8), 64), nn.Mish(), nn.Linear(64, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv(x)).squeeze(-1)


def frames_to_input(frames: np.ndarray, image_hw: tuple[int, int]) -> torch.Tensor:
    """(To,H,W,3) uint8 -> (To*3, h, w) float32 in [0, 1] (area-resized when sizes differ)."""
    x = torch.from_numpy(np.array(frames, dtype=np.uint8)).permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != tuple(image_hw):
        x = F.interpolate(x, size=tuple(image_hw), mode="area")
    return x.reshape(-1, *x.shape[-2:])


def save_classifier(path: Path, net: SuccessNet, spec: ClassifierSpec) -> dict[str, Any]:
    """Write ``path`` (.safetensors) and its ``.json`` sidecar atomically; returns the sidecar."""
    path = Path(path).with_suffix(".safetensors")
    meta = asdict(spec)
    state = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    blob = st_save(state, metadata={META_KEY: json.dumps(meta, sort_keys=True)})
    sidecar = dict(meta, sha256=hashlib.sha256(blob).hexdigest(), format="autoil-success-cnn/1")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, blob)
    write_bytes_atomic(path.with_suffix(".json"), json.dumps(sidecar, indent=1).encode())
    return sidecar


def load_classifier(path: Path) -> tuple[SuccessNet, ClassifierSpec, str]:
    """(net in eval mode, spec, sha256) from ``X.safetensors`` + ``X.json``.

    Raises ValueError when a file is missing, the hash differs from the sidecar's, or the
    weights do not fit the spec.
    """
    weights = Path(path).with_suffix(".safetensors")
    sidecar_path = weights.with_suffix(".json")
    if not weights.exists() or not sidecar_path.exists():
        raise ValueError(f"classifier checkpoint {weights} (+ .json sidecar) not found")
    blob = weights.read_bytes()
    sidecar = json.loads(sidecar_path.read_text())
    sha = hashlib.sha256(blob).hexdigest()
    if sidecar.get("sha256") != sha:
        raise ValueError(f"{weights}: sha256 {sha[:12]} does not match its sidecar")
    fields = {k: sidecar[k] for k in ("camera", "n_frames", "threshold", "metrics", "train")}
    spec = ClassifierSpec(
        image_hw=tuple(sidecar["image_hw"]), channels=tuple(sidecar["channels"]), **fields
    )
    net = SuccessNet(spec)
    try:
        net.load_state_dict(st_load(blob))
    except RuntimeError as exc:
        raise ValueError(f"{weights}: weights do not fit the spec: {exc}") from exc
    return net.eval(), spec, sha
