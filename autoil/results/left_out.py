"""The autonomous rollouts a policy's training left out for want of a usable tag: none had
reached them (``untagged``) or the success service could not judge them (``error``). A report
counts and names them, so that no rollout is silently absent from a training set.

From a train stage's record (``autoil.recipe.stages.train``: ``untagged_skipped_ids``,
``error_skipped_ids``, the conductor's own selection) and the learner's metrics
(``data/untagged_skipped``, ``data/error_skipped``); a run recorded before them reads ``None``.
"""

from __future__ import annotations

from typing import Any


def left_out_of(tr: dict[str, Any]) -> dict[str, Any]:
    """The ``data`` entries of one train stage: counts (None where not recorded) and ids."""
    out: dict[str, Any] = {}
    for kind in ("untagged", "error"):
        ids = tr.get(f"{kind}_skipped_ids")
        out[f"{kind}_skipped"] = None if ids is None else len(ids)
        out[f"{kind}_skipped_ids"] = ids
        learner = tr.get("metrics", {}).get(f"data/{kind}_skipped")
        out[f"{kind}_skipped_by_learner"] = None if learner is None else int(learner)
    return out


def cell(d: dict[str, Any]) -> str:
    """The report table's cell: ``untagged, error`` counts ('-' where not recorded)."""
    return ", ".join(
        "-" if d.get(k) is None else str(d[k]) for k in ("untagged_skipped", "error_skipped")
    )


def lines(policies: list[dict[str, Any]]) -> list[str]:
    """Below the report's table: each policy's left-out rollouts by name (nothing when none)."""
    out = []
    for p in policies:
        d = p["data"]
        for kind, what in (("untagged", "untagged"), ("error", "tagged error")):
            ids = d.get(f"{kind}_skipped_ids") or []
            if ids:
                shown = ", ".join(f"`{i}`" for i in ids[:20])
                more = f" and {len(ids) - 20} more (report.json)" if len(ids) > 20 else ""
                out.append(f"- `{p['version']}` left out {len(ids)} {what}: {shown}{more}")
    if not out:
        return []
    return [
        "Left out of training for want of a usable tag (filter F keeps only rollouts tagged "
        "success; `autoil episodes show ID` opens each):",
        "",
        *out,
        "",
    ]
