"""Build the detector of each task from a :class:`success.config.SuccessConfig`."""

from __future__ import annotations

from typing import Any

from success.config import SuccessConfig
from success.detectors.env import EnvDetector
from success.detectors.pixel import PixelRule


def make_detector(name: str, task: str, cfg: SuccessConfig, human_tags: Any = None) -> Any:
    """The detector ``name`` configured for ``task``. ``human`` needs ``human_tags`` (offline
    only). Raises ValueError when the configuration lacks what the detector needs."""
    if name == "env":
        return EnvDetector()
    if name == "pixel":
        if task not in cfg.pixel:
            raise ValueError(f"no pixel rule configured for task {task!r} ([success.pixel.{task}])")
        return PixelRule(cfg.pixel[task])
    if name == "classifier":
        if task not in cfg.classifiers:
            raise ValueError(f"no classifier checkpoint for task {task!r} (success.classifiers)")
        from success.detectors.classifier import ClassifierDetector  # torch only when used

        return ClassifierDetector(cfg.classifiers[task])
    if name == "human":
        if human_tags is None:
            raise ValueError("the human detector answers from recorded labels only (offline)")
        from success.detectors.human import HumanLabels

        return HumanLabels(human_tags)
    raise ValueError(f"unknown detector {name!r} (env, pixel, classifier, human)")


def make_detectors(cfg: SuccessConfig) -> dict[str, Any]:
    """task -> detector for every configured task the service runs (``human`` tasks skipped)."""
    return {
        task: make_detector(name, task, cfg)
        for task, name in cfg.detectors.items()
        if name != "human"
    }
