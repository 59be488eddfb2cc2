"""``human``: labels a person gave with ``autoil label`` (recorded as tags of detector ``human``).

A person cannot be asked from inside the service, so the service never runs this detector: tasks
configured ``human`` are left untagged for the labelling queue. Offline (``autoil success audit``,
``autoil success train``) a :class:`HumanLabels` answers from the recorded tags.
"""

from __future__ import annotations

from collections.abc import Mapping

from bus.messages import Tag
from episodes.format import Episode
from success.detectors.base import DetectorError

NAME = "human"


class HumanLabels:
    """``detect`` returns the newest human tag of the episode; DetectorError when it has none."""

    name = NAME
    version = "1"

    def __init__(self, tags: Mapping[str, Tag]):
        self.tags = tags
        """episode_id -> the newest ``human`` tag (``success``/``failure`` only)."""

    def detect(self, episode: Episode) -> tuple[bool, float]:
        tag = self.tags.get(episode.meta.episode_id)
        if tag is None or tag.label == "error":
            raise DetectorError("no human label yet (run autoil label)")
        return tag.label == "success", tag.score
