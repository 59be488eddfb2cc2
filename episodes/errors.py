"""The error every episode-file reader raises on a file it cannot read (a typed MessageError)."""

from __future__ import annotations

from bus.errors import MessageError


class EpisodeFileError(MessageError):
    """An episode file that cannot be read: missing, truncated, garbage, or inconsistent."""

    code = "episode_file"
