"""What every detector shares: the error it raises and the final-frames helper."""

from __future__ import annotations

import numpy as np

from bus.errors import MessageError
from episodes.format import Episode


class DetectorError(MessageError):
    """The detector cannot judge this episode (missing camera, no ground truth, too short...)."""

    code = "detector"


def final_frames(episode: Episode, camera: str, n: int) -> np.ndarray:
    """The last ``n`` frames (n,H,W,3) uint8 of ``camera``; DetectorError when absent or short."""
    images = episode.steps.obs.get(camera)
    if images is None:
        known = ", ".join(sorted(episode.steps.obs)) or "none"
        raise DetectorError(f"episode has no camera {camera!r} (observations: {known})")
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise DetectorError(f"{camera} is {images.dtype}{list(images.shape)}, not (n,H,W,3) uint8")
    if images.shape[0] < n:
        raise DetectorError(f"episode has {images.shape[0]} frames, the detector needs {n}")
    return images[images.shape[0] - n :]
