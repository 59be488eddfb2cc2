"""``classifier``: the learned success classifier (see :mod:`success.classifier_model`)."""

from __future__ import annotations

from pathlib import Path

import torch

from episodes.format import Episode
from success.classifier_model import frames_to_input, load_classifier
from success.detectors.base import final_frames


class ClassifierDetector:
    """Label = P(success) >= the calibrated threshold; score = P(success). Loads at construction
    (ValueError when the checkpoint is missing or does not verify); ``detect`` runs on the CPU,
    one episode at a time (~1 ms at 64x64)."""

    name = "classifier"

    def __init__(self, checkpoint: str | Path):
        self.net, self.spec, sha = load_classifier(Path(checkpoint))
        self.version = sha[:12]

    @torch.no_grad()
    def probability(self, episode: Episode) -> float:
        frames = final_frames(episode, self.spec.camera, self.spec.n_frames)
        x = frames_to_input(frames, self.spec.image_hw).unsqueeze(0)
        return float(torch.sigmoid(self.net(x))[0])

    def detect(self, episode: Episode) -> tuple[bool, float]:
        p = self.probability(episode)
        return p >= self.spec.threshold, p
