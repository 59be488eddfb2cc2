"""The policy vocabulary every policy class and the registry (:mod:`policies.algorithms`) share.

It sits below both: each policy module (``policies/{diffusion,act,idql}/``) and the registry
import it, and it imports neither, so the registry can name every policy without a circle.
"""

from __future__ import annotations

from collections.abc import Mapping


class ObservedKeys:
    """What a ``[policy]`` config shares across algorithms: the keys it reads (``obs_keys`` low-dim,
    ``cameras`` -> ``<camera>_image``) and the per-key ``normalization`` check."""

    obs_keys: tuple[str, ...]
    cameras: tuple[str, ...]
    normalization: Mapping[str, str]

    @property
    def image_keys(self) -> tuple[str, ...]:
        return tuple(f"{c}_image" for c in self.cameras)

    @property
    def input_keys(self) -> tuple[str, ...]:
        return self.obs_keys + self.image_keys

    def check_normalization(self) -> None:
        """Make ``normalization`` a plain dict; ValueError for a key that is neither an obs key
        nor ``action``."""
        object.__setattr__(self, "normalization", dict(self.normalization))  # copyable
        stray = sorted(set(self.normalization) - {*self.obs_keys, "action"})
        if stray:
            raise ValueError(
                f"normalization names {stray[0]!r}, which is neither an obs key nor "
                f"'action' (obs_keys: {list(self.obs_keys)})"
            )
