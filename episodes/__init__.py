"""The episode file format shared by actors, the store and the learner (one MCAP file per episode).

See ``docs/episode-format.md``. This package may import :mod:`bus` but no service package.
"""

from __future__ import annotations

from episodes.format import (
    FORMAT_VERSION,
    Episode,
    EpisodeFileError,
    concat_blocks,
    episode_bytes,
    episode_from_bytes,
    read_episode,
    read_meta,
    write_bytes_atomic,
    write_episode,
)

__all__ = [
    "FORMAT_VERSION",
    "Episode",
    "EpisodeFileError",
    "concat_blocks",
    "episode_bytes",
    "episode_from_bytes",
    "read_episode",
    "read_meta",
    "write_bytes_atomic",
    "write_episode",
]
