"""Stage keys: a hash of everything a recipe stage's outputs depend on, and run snapshots.

Two runs whose stages 1..j have equal keys produced the same stages 1..j (same human data
request, same training config and seed, the same evaluation), so a grid (``autoil
experiment``) runs them once: the first run to finish stage j leaves a **snapshot** of its
directory (store, learner work dirs, signing keys, ``state.json`` up to j), and the others
start as a copy of it (``autoil run --fork-from``) and run only their own later stages.

A key is cumulative, ``sha256(previous key, stage name, the config the stage reads)``, so a
stage is shared only when every stage before it is too. What a stage reads is the whole config
(every table) less what is known to matter only later or never:

* never (any stage): ``recipe.name`` (the run id is inherited by a fork), ``[bus]`` (where the
  processes talk, not what they compute);
* not before round 1 (``human``, ``train-0``, ``eval-0``): the round >= 1 knobs of ``[recipe]``
  (:data:`LATER_RECIPE_KEYS`), ``[policy_b]`` / ``[train_b]`` (algorithm B), and ``[data]``'s
  mixture, weights and autonomous filter (round 0 trains on the human source alone, where the
  learner replaces the mixture by that source: learner/service.py);
* not by ``human`` and ``train-0``: the evaluation knobs (:data:`EVAL_RECIPE_KEYS`);
* not by a collection (``collect-i``): how round i then trains (:data:`TRAIN_ONLY_RECIPE_KEYS`,
  ``[data]``'s mixture and weights, ``[policy_b]``, ``[train_b]``) — it rolls out pi_{i-1},
  whose own training (B's included, from round 1 on) is in the key already through
  ``train-{i-1}``'s — so the study's data-weights, training-modes and offline-RL comparisons
  share one autonomous round;
* not by ``human``: the learner's ``[policy]``, ``[train]``, ``[data]`` and round 0's gradient
  steps (``recipe.steps_first``), so every training seed, length and policy of a grid trains on
  the same demonstrations;
* the failure-guided knobs (``recipe.guided``, ``n_guided``, ``guided_only``) and novelty
  (``recipe.novelty``, ``[novelty]``) are round >= 1 training inputs: round 0 and a collection
  do not read them, so targeted / random, human / autonomous and novelty / plain cells share
  pi_0 and the round's ordinary collection (``guide-i``, ``ensemble-i`` and ``train-i`` read
  them).

Anything else counts, so a key may miss a sharing it could have had, never invent one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from autoil.recipe.config import RecipeError

LATER_RECIPE_KEYS = (
    "rounds",
    "autonomous_data",
    "n_autonomous",
    "n_autonomous_kept",
    "max_autonomous_attempts",
    "filter",
    "train_mode",
    "steps",
    "pretrain_steps",
    "guided",
    "n_guided",
    "guided_only",
    "guided_by_operator",
    "guided_radius_m",
    "collect_variant",
    "novelty",
)
"""``[recipe]`` keys read only by the stages of rounds >= 1."""
EVAL_RECIPE_KEYS = (
    "eval_trials",
    "eval_seed",
    "eval_horizon",
    "eval_success_rule",
    "eval_variants",
)
"""``[recipe]`` keys read only by the evaluation stages."""
ROUND0_DATA_KEYS = ("mixture", "weights", "autonomous_filter")
"""``[data]`` keys round 0 ignores (it trains on the human source alone)."""
TRAIN_ONLY_RECIPE_KEYS = (
    "rounds",
    "autonomous_data",
    "train_mode",
    "steps",
    "pretrain_steps",
    "guided",
    "n_guided",
    "guided_only",
    "guided_by_operator",
    "guided_radius_m",
    "novelty",
)
"""``[recipe]`` keys a collection stage does not read (they say how rounds train, and how many)."""
TRAIN_ONLY_DATA_KEYS = ("mixture", "weights")
"""``[data]`` keys a collection stage does not read."""
LEARNER_TABLES = ("policy", "train", "data")
"""The learner's tables: the human demonstrations (recorded by the cells, as ``[actor]`` and
``[reset]`` say, or imported) never read them."""
NEVER = ("bus",)
"""Tables no stage's outputs depend on."""


def _view(data: Mapping[str, Any], stage: str) -> dict[str, Any]:
    """The part of the config ``stage`` reads (see the module docstring)."""
    kind, _, rnd = stage.partition("-")
    round0 = kind == "human" or int(rnd or 0) == 0
    out = {k: v for k, v in json.loads(json.dumps(data)).items() if k not in NEVER}
    recipe = out.setdefault("recipe", {})
    recipe.pop("name", None)
    if round0:
        for k in LATER_RECIPE_KEYS:
            recipe.pop(k, None)
        out.pop("policy_b", None)
        out.pop("train_b", None)
        out.pop("novelty", None)
        for k in ROUND0_DATA_KEYS:
            out.get("data", {}).pop(k, None)
    if kind in ("human", "train") and round0:
        for k in EVAL_RECIPE_KEYS:
            recipe.pop(k, None)
    if kind == "collect":
        for k in TRAIN_ONLY_RECIPE_KEYS:
            recipe.pop(k, None)
        for k in TRAIN_ONLY_DATA_KEYS:
            out.get("data", {}).pop(k, None)
        out.pop("policy_b", None)
        out.pop("train_b", None)
        out.pop("novelty", None)
    if kind == "human":
        recipe.pop("steps_first", None)
        for k in LEARNER_TABLES:
            out.pop(k, None)
    return out


def stage_keys(data: Mapping[str, Any], stages: Iterable[str]) -> dict[str, str]:
    """{stage: key} for the stages of the config ``data`` (a parsed TOML), in order."""
    keys, prev = {}, ""
    for stage in stages:
        blob = json.dumps([prev, stage, _view(data, stage)], sort_keys=True, separators=(",", ":"))
        prev = keys[stage] = hashlib.sha256(blob.encode()).hexdigest()[:20]
    return keys


SKIP_DIRS = ("logs",)
"""Not part of a snapshot: the processes' logs stay with the run that wrote them."""


def copy_run(src: Path, dst: Path, state: Mapping[str, Any] | None = None) -> None:
    """Copy run directory ``src`` to ``dst`` (which must not exist) for a fork, atomically (a
    temporary folder renamed at the end): episode files (immutable once committed) hard-linked
    where the filesystem allows, SQLite databases through SQLite's backup (consistent while
    the store keeps writing), their -wal/-shm files left out, every other file copied;
    ``state``: written as ``dst/state.json`` instead of ``src``'s."""
    src, dst = Path(src), Path(dst)
    if dst.exists():
        raise FileExistsError(f"{dst} exists")
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    for root, dirs, files in os.walk(src):
        rel = Path(root).relative_to(src)
        dirs[:] = [d for d in dirs if not (rel == Path(".") and d in SKIP_DIRS)]
        (tmp / rel).mkdir(parents=True, exist_ok=True)
        for name in files:
            a, b = Path(root) / name, tmp / rel / name
            if name.endswith(("-wal", "-shm", ".partial")) or (
                state is not None and a == src / "state.json"
            ):
                continue
            if name.endswith((".sqlite", ".db")):
                source, target = sqlite3.connect(str(a)), sqlite3.connect(str(b))
                try:
                    source.backup(target)
                finally:
                    source.close()
                    target.close()
                continue
            if name.endswith(".mcap"):
                try:
                    os.link(a, b)
                    continue
                except OSError:
                    pass
            shutil.copy2(a, b)
    if state is not None:
        (tmp / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True))
    os.replace(tmp, dst)


def fork(snapshot: Path, out: Path, keys: Mapping[str, str], config_hash: str) -> list[str]:
    """Start run directory ``out`` as a copy of ``snapshot`` (a run directory left by
    :func:`copy_run`) for a config whose stage keys are ``keys``: every stage the snapshot
    finished must have this config's key for it (else ValueError: it is not this run's
    prefix); the copy keeps the snapshot's run id (its episodes carry it) and takes this
    config's hash. ``out`` must not exist or be empty. Returns the stages it brought."""
    snapshot, out = Path(snapshot), Path(out)
    try:
        state = json.loads((snapshot / "state.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--fork-from {snapshot}: no readable state.json ({exc})") from exc
    done = list(state.get("stages", {}))
    have = state.get("stage_keys", {})
    wrong = [s for s in done if s not in keys or have.get(s) != keys[s]]
    if wrong:
        raise ValueError(
            f"--fork-from {snapshot}: its stage {wrong[0]} was made from other inputs "
            "than this config's (stage keys differ); it is not a prefix of this run"
        )
    order = list(keys)
    if set(done) != set(order[: len(done)]):  # state.json keeps its stages sorted by name
        raise ValueError(
            f"--fork-from {snapshot}: its stages {done} are not the first stages "
            f"of this run ({order})"
        )
    if out.exists():
        if any(out.iterdir()):
            raise ValueError(f"--fork-from: {out} is not empty; a fork starts a new run directory")
        out.rmdir()
    out.parent.mkdir(parents=True, exist_ok=True)
    copy_run(snapshot, out, {**state, "config_hash": config_hash})
    return [s for s in order if s in done]


def snapshots_owed(snapshots: dict[str, Path], done: list[str]) -> list[str]:
    """The ``--snapshot-after`` stages a resumed run must still leave (finished, folder not
    made yet: a crash came in between); RecipeError for one it is past (the store holds later
    stages' episodes now). A snapshot already left is not owed: its owner may fail later and
    be resumed with the same flags."""
    owed = [s for s in snapshots if s in done and not snapshots[s].exists()]
    for stage in owed:
        if stage != done[-1]:
            raise RecipeError(
                f"--snapshot-after {stage}: the run is past that stage "
                f"({done[-1]} finished); it can no longer be snapshotted"
            )
    return owed
