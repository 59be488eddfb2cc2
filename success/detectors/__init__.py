"""Success detectors: each implements ``autoil.core.SuccessDetector`` (``name``, ``version``,
``detect(episode) -> (label, score)``) and raises :class:`DetectorError` when it cannot judge an
episode (the service then publishes an ``error`` tag carrying the reason)."""

from __future__ import annotations

from success.detectors.base import DetectorError
from success.detectors.factory import make_detector, make_detectors

__all__ = ["DetectorError", "make_detector", "make_detectors"]
