"""When the success service tries an episode again: per-episode attempts and backoff.

Two kinds of retry, both driven by the reconciliation passes of :mod:`success.service`:

* **deferred** episodes: their fetch failed transiently (a timeout, the store answered ``io`` or
  ``busy``: :class:`success.tagger.TagDeferred`) after the tagger's own bounded retries. They got
  no tag, so they stay in the store's untagged listing; each pass takes those that are due. The
  backoff doubles per failure up to ``max_backoff_s``; they are never given up (the store lists
  them untagged, and the learner counts and names them, until a read succeeds).
* **error-tagged** episodes (newest tag ``error``: undecodable, no detector, a detector that
  could not judge it, or one made by an older run for a read that failed): re-detected at most
  ``error_retries`` times per process, with the same backoff, then left as they are (logged
  once). A poison episode costs a bounded number of fetches, not a spin.

In memory only (no global state: one book per service); a restarted service tries again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

log = logging.getLogger("autoil.success")


@dataclass
class _Entry:
    failures: int
    due_s: float


class RetryBook:
    """Attempts and next due time per episode id (monotonic seconds, passed in by the caller)."""

    def __init__(self, base_backoff_s: float, max_backoff_s: float, error_retries: int):
        self.base_backoff_s, self.max_backoff_s = base_backoff_s, max_backoff_s
        self.error_retries = error_retries
        self._deferred: dict[str, _Entry] = {}
        self._errors: dict[str, _Entry] = {}

    def _backoff_s(self, failures: int) -> float:
        return min(self.max_backoff_s, self.base_backoff_s * 2 ** (failures - 1))

    # --- deferred (transient failures) ---------------------------------------------------------
    def defer(self, episode_id: str, now_s: float) -> tuple[int, float]:
        """Count one transient failure: (failures so far, seconds until it is due again)."""
        entry = self._deferred.setdefault(episode_id, _Entry(0, now_s))
        entry.failures += 1
        wait_s = self._backoff_s(entry.failures)
        entry.due_s = now_s + wait_s
        return entry.failures, wait_s

    def deferred_due(self, episode_id: str, now_s: float) -> bool:
        """True unless ``episode_id`` is deferred and its backoff has not run out."""
        entry = self._deferred.get(episode_id)
        return entry is None or now_s >= entry.due_s

    def next_due_s(self) -> float | None:
        """The earliest time a deferred episode is due again; None when none is deferred."""
        return min((e.due_s for e in self._deferred.values()), default=None)

    @property
    def deferred(self) -> list[str]:
        """Episodes whose last attempt failed transiently (no tag yet)."""
        return sorted(self._deferred)

    def forget_deferred_except(self, untagged: set[str]) -> None:
        """After a whole pass over the store's untagged episodes: forget deferred episodes it
        did not list (a tag reached them another way)."""
        for eid in [e for e in self._deferred if e not in untagged]:
            del self._deferred[eid]

    def done(self, episode_id: str) -> None:
        """The episode got a tag (or a tag of it was seen): forget its deferral."""
        self._deferred.pop(episode_id, None)

    # --- error-tagged episodes -----------------------------------------------------------------
    def error_due(self, episode_id: str, now_s: float) -> bool:
        """May the reconciliation re-detect this error-tagged episode now?"""
        entry = self._errors.get(episode_id)
        if entry is None:
            return self.error_retries > 0
        return entry.failures < self.error_retries and now_s >= entry.due_s

    def error_again(self, episode_id: str, now_s: float, reason: str) -> None:
        """A re-detection ended in ``error`` again; after ``error_retries`` it is left."""
        entry = self._errors.setdefault(episode_id, _Entry(0, now_s))
        entry.failures += 1
        entry.due_s = now_s + self._backoff_s(entry.failures)
        if entry.failures >= self.error_retries:
            log.warning(
                "%s: still an error after %d re-detection(s); left tagged error (%s)",
                episode_id,
                entry.failures,
                reason,
            )

    def error_cleared(self, episode_id: str) -> None:
        self._errors.pop(episode_id, None)
