"""``pixel``: the study's scripted rule on the final camera frame(s) and the gripper state.

Rule (all must hold): in each of the last ``last_frames`` frames of ``camera``, at least
``min_pixels`` pixels inside ``region`` have a colour inside [``lower``, ``upper``]; and the
gripper command was ``open`` (< 0) / ``closed`` (> 0) / ``any`` over the last ``gripper_steps``
actions. For Lift: the red cube is seen above the table band of the agentview image while the
gripper is closed on it.

Score: ``colour * gripper`` where ``colour = min(1, matches / (2 * min_pixels))`` over the
weakest frame and ``gripper`` = the fraction of the last k steps meeting the condition; it is a
soft confidence, the label is the rule itself.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict

import numpy as np

from episodes.format import Episode
from success.config import PixelRuleConfig
from success.detectors.base import DetectorError, final_frames


def rgb_to_hsv(images: np.ndarray) -> np.ndarray:
    """(...,3) uint8 RGB -> (...,3) float32 HSV with H in degrees [0, 360), S and V in [0, 1]."""
    rgb = images.astype(np.float32) / 255.0
    v = rgb.max(axis=-1)
    c = v - rgb.min(axis=-1)
    s = np.where(v > 0, c / np.maximum(v, 1e-12), 0.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    safe = np.maximum(c, 1e-12)
    h = np.where(
        v == r, ((g - b) / safe) % 6.0, np.where(v == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)
    )
    h = np.where(c > 0, h * 60.0, 0.0)
    return np.stack([h, s, v], axis=-1).astype(np.float32)


def colour_mask(images: np.ndarray, cfg: PixelRuleConfig) -> np.ndarray:
    """(...,H,W) bool: pixels whose colour lies inside the configured range."""
    lo, hi = np.asarray(cfg.lower, np.float32), np.asarray(cfg.upper, np.float32)
    if cfg.colour_space == "rgb":
        x = images.astype(np.float32)
        return np.all((x >= lo) & (x <= hi), axis=-1)
    hsv = rgb_to_hsv(images)
    h = hsv[..., 0]
    hue_ok = (h >= lo[0]) & (h <= hi[0]) if lo[0] <= hi[0] else (h >= lo[0]) | (h <= hi[0])
    rest = np.all((hsv[..., 1:] >= lo[1:]) & (hsv[..., 1:] <= hi[1:]), axis=-1)
    return hue_ok & rest


def region_slices(shape_hw: tuple[int, int], region: tuple[float, ...]) -> tuple[slice, slice]:
    h, w = shape_hw
    r0, r1, c0, c1 = region
    return (
        slice(int(round(r0 * h)), max(int(round(r1 * h)), 1)),
        slice(int(round(c0 * w)), max(int(round(c1 * w)), 1)),
    )


class PixelRule:
    """The scripted pixel rule for one task; ``version`` is a hash of its parameters."""

    name = "pixel"

    def __init__(self, cfg: PixelRuleConfig):
        self.cfg = cfg
        blob = json.dumps(asdict(cfg), sort_keys=True).encode()
        self.version = "1-" + hashlib.sha256(blob).hexdigest()[:8]

    def region_counts(self, frames: np.ndarray) -> np.ndarray:
        """(n,) matching pixels inside the region, per frame of (n,H,W,3)."""
        rows, cols = region_slices(frames.shape[1:3], self.cfg.region)
        return colour_mask(frames[:, rows, cols], self.cfg).sum(axis=(1, 2))

    def gripper_fraction(self, episode: Episode) -> float:
        """Fraction of the last k actions meeting the gripper condition (1.0 for ``any``)."""
        if self.cfg.gripper == "any":
            return 1.0
        actions = episode.steps.actions
        k = self.cfg.gripper_steps
        if actions.shape[0] < k or actions.ndim != 2:
            raise DetectorError(f"episode has {actions.shape[0]} steps, the rule needs {k}")
        grip = actions[-k:, self.cfg.gripper_action_index]
        ok = grip > 0 if self.cfg.gripper == "closed" else grip < 0
        return float(ok.mean())

    def detect(self, episode: Episode) -> tuple[bool, float]:
        frames = final_frames(episode, self.cfg.camera, self.cfg.last_frames)
        counts = self.region_counts(frames)
        weakest = int(counts.min())
        colour = min(1.0, weakest / (2.0 * self.cfg.min_pixels))
        gripper = self.gripper_fraction(episode)
        label = weakest >= self.cfg.min_pixels and gripper == 1.0
        return label, float(colour * gripper)
