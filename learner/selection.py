"""Which stored episodes a training request admits: one rule for the learner service (which
fetches them) and the recipe's conductor (which checks the learner trained on them).

From the store's index rows (``EpisodeRow``, in commit order) and the request's ``params``:

* ``run_id``: only that run's episodes (applied by the store query, not here);
* ``sources`` (comma-separated, e.g. ``human``): only those sources;
* ``max_round``: human demonstrations and autonomous rollouts of rounds <= it (a failure-guided
  round's human demonstrations carry its round); ``min_round``: autonomous rollouts of rounds
  >= it (the recipe's ``autonomous_data = "latest"``);
* ``filter`` (``success`` | ``all``, default the learner's ``autonomous_filter``): filter F on
  autonomous rollouts by their newest tag; under ``success`` one without a usable tag (none
  yet, or ``error``: the success service could not judge it) is left out and returned as such,
  so that the learner and the report count and name it;
* ``max_autonomous_per_round``: the first K kept *ordinary* rollouts of each round by their
  seeds (local cells and a fleet's leased trials alike: which cell finished first must not
  matter; rows without a seed last, by commit time)
  (``recipe.n_autonomous_kept``); rollouts of another collection are not counted in K;
* a recipe trial committed twice (``EpisodeRow.trial``) counts once: its first episode;
* ``autonomous_collections`` (comma-separated labels, ``-`` for the ordinary collection):
  autonomous rollouts of those collections only (``EpisodeRow.collection``; the recipe's
  ``guided_only``). Human demonstrations of every collection are kept.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from episodes.trials import first_per_trial
from learner.dataset import first_kept_per_round


def select_rows(
    human: Sequence[Any],
    auto: Sequence[Any],
    params: Mapping[str, str],
    default_filter: str = "success",
) -> tuple[list, list, list]:
    """(human, kept autonomous, autonomous left out for want of a usable tag) rows of the
    selection; the last holds the untagged (``label`` None) and ``error``-tagged rows, split
    them with :func:`split_unusable`."""
    filt = params.get("filter", default_filter)
    if filt not in ("success", "all"):
        raise ValueError(f"filter must be 'success' or 'all', got {filt!r}")
    # a trial run twice (its lease expired, the first cell delivered after all) counts once
    human, auto = first_per_trial(human), first_per_trial(auto)
    if "max_round" in params:
        top = int(params["max_round"])
        human = [r for r in human if r.round <= top]
        auto = [r for r in auto if r.round <= top]
    if "min_round" in params:
        auto = [r for r in auto if r.round >= int(params["min_round"])]
    if params.get("sources"):  # e.g. round 0 of the recipe: human demonstrations only
        wanted = params["sources"].split(",")
        human = human if "human" in wanted else []
        auto = auto if "autonomous" in wanted else []
    if "autonomous_collections" in params:
        labels = {"" if x == "-" else x for x in params["autonomous_collections"].split(",")}
        auto = [r for r in auto if getattr(r, "collection", "") in labels]
    untagged: list = []
    if filt == "success":
        untagged = [r for r in auto if r.label in (None, "error")]
        auto = [r for r in auto if r.label == "success"]
    if "max_autonomous_per_round" in params:
        ordinary = [r for r in auto if not getattr(r, "collection", "")]
        other = [r for r in auto if getattr(r, "collection", "")]
        auto = first_kept_per_round(ordinary, int(params["max_autonomous_per_round"])) + other
    return human, auto, untagged


def split_unusable(rows: Sequence[Any]) -> tuple[list[str], list[str]]:
    """(untagged ids, error-tagged ids), each sorted, of ``select_rows``'s rows left out."""
    untagged = sorted(r.episode_id for r in rows if r.label is None)
    errored = sorted(r.episode_id for r in rows if r.label == "error")
    return untagged, errored
