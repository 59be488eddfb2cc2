"""``env``: the simulator's ground truth recorded in the episode (``meta.env_success``)."""

from __future__ import annotations

from episodes.format import Episode
from success.detectors.base import DetectorError


class EnvDetector:
    """Label = ``episode.meta.env_success``; score 1.0 or 0.0; DetectorError when it is None
    (a real robot, or a cell that could not evaluate success)."""

    name = "env"
    version = "1"

    def detect(self, episode: Episode) -> tuple[bool, float]:
        truth = episode.meta.env_success
        if truth is None:
            raise DetectorError("episode has no simulator ground truth (env_success unknown)")
        return bool(truth), 1.0 if truth else 0.0
