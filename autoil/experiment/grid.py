"""A grid file: a base recipe config and the axes to vary; its cells and what they share.

::

    [experiment]
    name = "lift-scales"                   # the grid's name (results, progress)
    base = "../lift_smoke.toml"            # the recipe every cell starts from (relative to
                                           # this file)
    baseline = 0                           # the cell every other is compared with (its index)

    [set]                                  # fixed overrides of every cell (optional)
    "recipe.eval_trials" = 50

    [axes]                                 # dotted keys of any table; the cells: their product
    "recipe.n_autonomous_kept" = [0, 20, 80]
    "train.seed" = [0, 1, 2]

An axis named ``variant`` takes whole settings per value, for comparisons that differ in more
than one key (the study's training modes; "Scratch Add" is scratch training without the 50-50
mixture)::

    variant = [{name = "scratch"},
               {name = "scratch-add", "data.mixture" = "aggregate"},
               {name = "finetune", "recipe.train_mode" = "finetune"}]

Each value is a table: ``name`` (its label in the tables) and the dotted keys it sets, and
optionally ``tables``: a TOML file (relative to the grid file) whose tables replace the cell's
tables of the same names, whole, before the value's own keys apply — for a variant that is
another policy class (``[policy]`` and ``[train]`` of ACT) or adds algorithm B
(``[policy_b]``, ``[train_b]``)::

    variant = [{name = "Diffusion Policy"}, {name = "ACT", tables = "act_cpu.toml"}]

Cells are the product of the axes in the file's order (the last axis varies fastest), numbered
from 0; each is one recipe run (``autoil run``) on the base config with ``[set]`` and its axis
values applied. Every cell's config is checked (``[recipe]``, ``[policy]`` ``[train]``
``[data]``, B's) before anything runs. :func:`plan` finds what cells share: cell c forks from
the deepest stage whose key (:mod:`autoil.recipe.keys`) an earlier cell has too, and the first
cell with that key leaves a snapshot of its run right after the stage.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from autoil.recipe.config import RecipeConfig
from autoil.recipe.keys import stage_keys
from bus import config as cfglib
from bus.errors import ConfigError
from bus.keys import check_id

MAX_CELLS = 1000
"""A grid larger than this is refused (a typo in an axis, most likely)."""


@dataclass(frozen=True)
class Cell:
    """One recipe run of the grid."""

    index: int
    axes: dict[str, Any]
    """{dotted key: value} of this cell."""
    data: dict[str, Any]
    """The cell's whole config (base + [set] + axes), as parsed TOML."""
    keys: dict[str, str]
    """{stage: key} of its recipe's stages."""

    @property
    def id(self) -> str:
        return f"c{self.index:03d}"

    def label(self) -> str:
        return ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in self.axes.items()) or "base"


@dataclass(frozen=True)
class Grid:
    name: str
    path: Path
    base: Path
    axes: dict[str, list[Any]]
    cells: list[Cell]
    baseline: int = 0
    text: str = field(default="", repr=False)
    """The grid file's text (recorded with the results)."""

    def hash(self) -> str:
        return cfglib.config_hash({"grid": self.text, "cells": [c.data for c in self.cells]})


def set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """``data["a"]["b"] = value`` for ``"a.b"``, making tables on the way; ConfigError where a
    part is not a table."""
    parts = [p for p in dotted.split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"axis {dotted!r}: name a table and a key, e.g. recipe.n_human")
    cfglib.set_path(data, parts, value, f"axis {dotted!r}")


def check_cell(data: Mapping[str, Any], where: str) -> RecipeConfig:
    """The cell's recipe, after every table autoil run would check; ConfigError naming the cell."""
    from autoil.recipe.config import check_algorithm_b
    from learner.train import load_experiment
    from learner.variants import experiment_tables

    try:
        recipe = cfglib.load(RecipeConfig, data, "recipe")
        a = load_experiment(experiment_tables(data))
        if "policy_b" in data or "train_b" in data:
            check_algorithm_b(recipe, a, load_experiment(experiment_tables(data, "b")))
    except (ConfigError, ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    return recipe


def load_grid(path: Path) -> Grid:
    """Parse and expand a grid file; ConfigError for anything a user must fix."""
    path = Path(path)
    raw = cfglib.read_toml(path)
    unknown = sorted(set(raw) - {"experiment", "set", "axes"})
    if unknown:
        raise ConfigError(
            f"{path}: unknown table [{unknown[0]}] (a grid has [experiment], [set], [axes])"
        )
    exp = raw.get("experiment", {})
    bad = sorted(set(exp) - {"name", "base", "baseline"})
    if bad:
        raise ConfigError(f"{path}: unknown key experiment.{bad[0]} (known: name, base, baseline)")
    if "base" not in exp:
        raise ConfigError(
            f"{path}: experiment.base (the recipe config every cell starts from) is required"
        )
    base = (path.parent / str(exp["base"])).resolve()
    base_data = cfglib.read_toml(base)
    raw_axes = raw.get("axes", {})
    for key, values in raw_axes.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: axis {key!r} must be a non-empty list of values")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise ConfigError(f"{path}: axis {key!r} repeats a value")
    variants = _variants(path, raw_axes.get(VARIANT, []))
    axes = {k: (list(variants) if k == VARIANT else v) for k, v in raw_axes.items()}
    n = math.prod(len(v) for v in axes.values())
    if n > MAX_CELLS:
        raise ConfigError(f"{path}: {n} cells (more than {MAX_CELLS}); check the axes")
    cells = []
    for i, combo in enumerate(itertools.product(*axes.values())):
        data = json.loads(json.dumps(base_data))
        for key, value in raw.get("set", {}).items():
            set_dotted(data, key, value)
        values = dict(zip(axes, combo))
        where = f"{path} cell c{i:03d} ({', '.join(f'{k}={v}' for k, v in values.items())})"
        touched = {k.split(".")[0]: k for k in raw.get("set", {})}
        for key, value in values.items():
            tables, settings = variants[value] if key == VARIANT else ({}, {key: value})
            lost = sorted(set(touched) & set(tables))
            if lost:  # replacing the table would drop that setting without a word
                raise ConfigError(
                    f"{where}: variant {value!r}'s tables file replaces "
                    f"[{lost[0]}], which {touched[lost[0]]} set before it; "
                    "set it in the variant or in the file"
                )
            data.update(json.loads(json.dumps(tables)))  # first: the settings may refine them
            for k, v in settings.items():
                set_dotted(data, k, v)
                touched.setdefault(k.split(".")[0], k)
        recipe = check_cell(data, where)
        cells.append(Cell(i, values, data, stage_keys(data, recipe.stages())))
    baseline = exp.get("baseline", 0)
    if not isinstance(baseline, int) or not 0 <= baseline < len(cells):
        raise ConfigError(f"{path}: experiment.baseline must be a cell index in [0, {len(cells)})")
    name = str(exp.get("name", path.stem))
    try:
        check_id(name, "experiment.name")
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return Grid(name, path.resolve(), base, dict(axes), cells, baseline, path.read_text())


VARIANT = "variant"
"""The axis whose values are named sets of settings (see the module docstring)."""
TABLES = "tables"
"""A variant's key naming a file of whole tables it replaces."""


def _variants(path: Path, values: list[Any]) -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """{name: (tables of its ``tables`` file, {dotted key: value})} of a ``variant`` axis;
    ConfigError for a malformed one."""
    out: dict[str, dict[str, Any]] = {}
    for i, v in enumerate(values):
        name = v.get("name") if isinstance(v, dict) else None
        if not isinstance(name, str) or not name:
            raise ConfigError(
                f"{path}: axis variant[{i}] must be a table with a name, e.g. "
                '{name = "scratch-add", "data.mixture" = "aggregate"}'
            )
        if name in out:
            raise ConfigError(f"{path}: axis variant: two variants named {name!r}")
        tables = _tables(path, f"variant {name!r}", v[TABLES]) if TABLES in v else {}
        out[name] = (tables, {k: x for k, x in v.items() if k not in ("name", TABLES)})
    return out


def _tables(path: Path, where: str, file: Any) -> dict[str, dict[str, Any]]:
    """The tables of a variant's ``tables`` file; ConfigError naming what is wrong."""
    if not isinstance(file, str) or not file:
        raise ConfigError(f'{path}: {where}: tables must name a TOML file, e.g. "act_cpu.toml"')
    target = path.parent / file
    if not target.is_file():
        raise ConfigError(f"{path}: {where}: tables file {target} does not exist")
    data = cfglib.read_toml(target)
    loose = sorted(k for k, v in data.items() if not isinstance(v, dict))
    if loose or not data:
        raise ConfigError(
            f"{target}: a variant's tables file holds only tables "
            f"({'found ' + repr(loose[0]) if loose else 'found none'})"
        )
    return data


@dataclass(frozen=True)
class Fork:
    """Cell ``cell`` starts as a copy of the snapshot ``key`` (after ``stage``), which cell
    ``source`` leaves."""

    cell: int
    stage: str
    key: str
    source: int


def plan(cells: list[Cell]) -> tuple[dict[int, Fork], dict[int, dict[str, str]]]:
    """(forks by cell, snapshots by cell: {stage: key}) — see the module docstring."""
    owner: dict[str, int] = {}
    forks: dict[int, Fork] = {}
    snaps: dict[int, dict[str, str]] = {}
    for cell in cells:
        deepest = None
        for stage, key in cell.keys.items():
            if key not in owner:
                break
            deepest = Fork(cell.index, stage, key, owner[key])
        if deepest is not None:
            forks[cell.index] = deepest
            snaps.setdefault(deepest.source, {})[deepest.stage] = deepest.key
        for key in cell.keys.values():
            owner.setdefault(key, cell.index)
    return forks, snaps


def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML text of plain parsed-TOML data (tables, str, int, float, bool, lists): a cell's
    config file (tomli-w: any string, an emoji too, round-trips through ``tomllib``)."""
    import tomli_w

    return tomli_w.dumps(data)
