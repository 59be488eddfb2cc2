"""Algorithm B of a recipe file: its ``[policy_b]`` table (and ``[train_b]``, keys that replace
``[train]``'s) beside algorithm A's ``[policy]``.

The recipe trains pi_0 with A on the human data and every later round with B (the study's A and
B). Without ``[policy_b]``, B is A. With it, the recipe runs a second learner (``autoil learner
--variant b``) that trains B; ``[data]`` is the same for both. ``experiment_tables`` is the one
place that turns a file's tables into the ``[policy] [train] [data]`` of either.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bus.errors import ConfigError

VARIANT_TABLES = ("policy_b", "train_b")
"""Tables of algorithm B (a learner of A reads neither)."""


def experiment_tables(data: Mapping[str, Any], variant: str = "") -> dict[str, Any]:
    """The ``policy``, ``train`` and ``data`` tables of algorithm A (``variant = ""``) or B
    (``"b"``: ``[policy_b]``, ``[train]`` updated by ``[train_b]``); ConfigError when B is asked
    for and the file has no ``[policy_b]``."""
    if variant not in ("", "b"):
        raise ConfigError(f"unknown variant {variant!r} (known: b, for [policy_b])")
    if not variant:
        return {k: data[k] for k in ("policy", "train", "data") if k in data}
    if "policy_b" not in data:
        raise ConfigError("variant b: the config has no [policy_b] table (algorithm B)")
    for table in VARIANT_TABLES:
        if table in data and not isinstance(data[table], Mapping):
            raise ConfigError(f"[{table}] must be a table")
    return {
        "policy": data["policy_b"],
        "train": {**data.get("train", {}), **data.get("train_b", {})},
        "data": data.get("data", {}),
    }
