"""``autoil experiment`` without processes: grid files, stage keys, the sharing plan, forks and
snapshots, the tables. (The grid end to end, with a killed cell: tests/recipe/test_run.py.)"""

from __future__ import annotations

import json
import os
import sqlite3
import sys
import tomllib
from pathlib import Path

import pytest

from autoil.experiment import main as experiment_main
from autoil.experiment import results
from autoil.experiment.grid import dump_toml, load_grid, plan
from autoil.recipe.keys import copy_run, fork, stage_keys
from bus.errors import ConfigError
from tests.conftest import REPO

TINY = REPO / "tests" / "recipe" / "tiny_recipe.toml"
STAGES = ["human", "train-0", "eval-0", "collect-1", "train-1", "eval-1"]


def _grid(tmp_path: Path, axes: str, extra: str = "") -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(f'[experiment]\nname = "g"\nbase = "{TINY}"\n{extra}\n[axes]\n{axes}\n')
    return path


def _base() -> dict:
    return tomllib.loads(TINY.read_text())


def _shared(a: dict, b: dict) -> list[str]:
    """The stages two configs share (equal keys, in order, up to the first that differs)."""
    ka, kb = stage_keys(a, STAGES), stage_keys(b, STAGES)
    out = []
    for s in STAGES:
        if ka[s] != kb[s]:
            break
        out.append(s)
    return out


@pytest.mark.parametrize(
    ("table", "key", "value", "shared"),
    [
        ("recipe", "n_autonomous_kept", 5, ["human", "train-0", "eval-0"]),  # data scales
        ("recipe", "train_mode", "finetune", STAGES[:4]),  # one autonomous round
        ("recipe", "steps", 5, STAGES[:4]),
        ("train_b", "lr", 1e-4, STAGES[:4]),
        ("data", "weights", {"human": 0.75, "autonomous": 0.25}, STAGES[:4]),
        ("data", "mixture", "weighted", STAGES[:4]),  # round 0: human alone
        ("policy_b", "num_samples", 8, STAGES[:4]),  # collect-1 rolls out A's pi_0
        ("recipe", "filter", "success", ["human", "train-0", "eval-0"]),  # what the round keeps
        ("recipe", "eval_trials", 3, ["human", "train-0"]),  # a new evaluation
        ("train", "seed", 1, ["human"]),  # another pi_0
        ("recipe", "steps_first", 30, ["human"]),
        ("policy", "down_dims", [8, 16], ["human"]),
        ("recipe", "n_human", 5, []),
        ("actor", "horizon", 50, []),
        ("recipe", "name", "other", STAGES),  # names change nothing
        ("bus", "mode", "client", STAGES),
    ],
)
def test_stage_keys_share_exactly_what_a_change_leaves_alone(table, key, value, shared):
    a, b = _base(), _base()
    b.setdefault(table, {})[key] = value
    assert _shared(a, b) == shared
    assert stage_keys(a, STAGES) == stage_keys(_base(), STAGES)  # deterministic


def test_plan_forks_each_cell_from_the_deepest_earlier_match(tmp_path):
    grid = load_grid(_grid(tmp_path, '"train.seed" = [0, 1]\n"recipe.n_autonomous_kept" = [2, 1]'))
    assert [c.axes for c in grid.cells] == [
        {"train.seed": 0, "recipe.n_autonomous_kept": 2},
        {"train.seed": 0, "recipe.n_autonomous_kept": 1},
        {"train.seed": 1, "recipe.n_autonomous_kept": 2},
        {"train.seed": 1, "recipe.n_autonomous_kept": 1},
    ]
    forks, snaps = plan(grid.cells)
    assert {i: (f.stage, f.source) for i, f in forks.items()} == {
        1: ("eval-0", 0),
        2: ("human", 0),
        3: ("eval-0", 2),
    }
    assert snaps == {
        0: {"eval-0": forks[1].key, "human": forks[2].key},
        2: {"eval-0": forks[3].key},
    }
    assert (
        grid.cells[0].data["train"]["seed"] == 0
        and grid.cells[3].data["recipe"]["n_autonomous_kept"] == 1
    )
    assert grid.hash() == load_grid(tmp_path / "grid.toml").hash()


@pytest.mark.parametrize(
    ("axes", "extra", "match"),
    [
        ('"recipe.n_humans" = [1, 2]', "", "unknown config key recipe.'n_humans'"),
        ('"recipe.filter" = ["success", "some"]', "", r"cell c001 \(recipe.filter=some\)"),
        ('"recipe.n_human" = []', "", "non-empty list"),
        ('"recipe.n_human" = [2, 2]', "", "repeats a value"),
        ('"n_human" = [1]', "", "name a table and a key"),
        ('"recipe.n_human" = [1]', "baseline = 3", "experiment.baseline"),
        ('"recipe.n_human" = [1]', "jobs = 3", "unknown key experiment.jobs"),
        (
            'variant = [{"recipe.train_mode" = "finetune"}]',
            "",
            r"variant\[0\] must be a table with a name",
        ),
        ('variant = ["scratch"]', "", "must be a table with a name"),
        (
            'variant = [{name = "a"}, {name = "a", "recipe.n_human" = 2}]',
            "",
            "two variants named 'a'",
        ),
        (
            'variant = [{name = "a", "recipe.n_humans" = 2}]',
            "",
            "unknown config key recipe.'n_humans'",
        ),
        (
            'variant = [{name = "a", tables = "none.toml"}]',
            "",
            "tables file .*none.toml does not exist",
        ),
        ('variant = [{name = "a", tables = 3}]', "", "tables must name a TOML file"),
    ],
)
def test_bad_grids_are_clear_errors(tmp_path, axes, extra, match):
    with pytest.raises(ConfigError, match=match):
        load_grid(_grid(tmp_path, axes, extra))


def test_variant_axis_sets_several_keys_per_value(tmp_path):
    """The study's training modes: its "Scratch" differs from "Scratch Add" (the tiny recipe:
    aggregate) in the mixture only, pre-train + fine-tune in three keys."""
    grid = load_grid(
        _grid(
            tmp_path,
            'variant = [{name = "add"}, {name = "50-50", '
            '"data.mixture" = "weighted", "data.weights" = {human = 0.5, '
            'autonomous = 0.5}}, {name = "pretrain-ft", "recipe.pretrain_steps" = 5, '
            '"recipe.train_mode" = "pretrain_finetune", "train.lr" = 1e-4}]',
        )
    )
    assert [c.axes for c in grid.cells] == [{"variant": n} for n in ("add", "50-50", "pretrain-ft")]
    assert grid.axes == {"variant": ["add", "50-50", "pretrain-ft"]}
    assert [c.label() for c in grid.cells][1] == "variant=50-50"
    base, mix, ft = (c.data for c in grid.cells)
    assert base == _base() and mix["recipe"] == base["recipe"]
    assert mix["data"]["mixture"] == "weighted" and mix["data"]["weights"]["autonomous"] == 0.5
    assert ft["recipe"]["train_mode"] == "pretrain_finetune" and ft["train"]["lr"] == 1e-4
    forks, _ = plan(grid.cells)
    # 50-50 changes how round 1 trains only: pi_0 and its rollouts are shared; [train] lr is
    # round 0's too: the demos only
    assert {i: f.stage for i, f in forks.items()} == {1: "collect-1", 2: "human"}


def test_a_variants_tables_file_replaces_whole_tables(tmp_path):
    """The policy-class comparison: a variant whose [policy] and [train] are ACT's (DP's keys
    gone, not merged), its own dotted keys applied after the file; nothing of round 0 shared."""
    (tmp_path / "act.toml").write_text(
        '[policy]\nalgorithm = "act"\nname = "act-tiny"\nobs_keys = ["object", "robot0_eef_pos"]\n'
        "horizon = 8\nn_action_steps = 4\ndim_model = 16\nn_heads = 2\ndim_feedforward = 32\n"
        "n_encoder_layers = 1\nn_decoder_layers = 1\nn_vae_encoder_layers = 1\nlatent_dim = 4\n"
        "[train]\nsteps = 20\nbatch_size = 8\nlr = 1e-4\n"
    )
    grid = load_grid(
        _grid(
            tmp_path,
            'variant = [{name = "DP"}, {name = "ACT", tables = "act.toml", "train.lr" = 3e-4}]',
        )
    )
    dp, act = (c.data for c in grid.cells)
    assert dp == _base() and act["policy"]["algorithm"] == "act"
    assert "down_dims" not in act["policy"] and "num_threads" not in act["train"]  # replaced whole
    assert (
        act["train"]["lr"] == 3e-4 and act["recipe"] == dp["recipe"] and act["data"] == dp["data"]
    )
    forks, _ = plan(grid.cells)
    assert {i: f.stage for i, f in forks.items()} == {1: "human"}  # the demos only
    with pytest.raises(ConfigError, match=r"replaces \[train\], which train.seed set before it"):
        load_grid(
            _grid(tmp_path, '"train.seed" = [1]\nvariant = [{name = "ACT", tables = "act.toml"}]')
        )
    with pytest.raises(ConfigError, match=r"replaces \[policy\], which policy.horizon set"):
        load_grid(
            _grid(
                tmp_path,
                'variant = [{name = "ACT", tables = "act.toml"}]',
                '[set]\n"policy.horizon" = 8',
            )
        )
    (tmp_path / "loose.toml").write_text("steps = 3\n[train]\nsteps = 4\n")
    with pytest.raises(ConfigError, match="holds only tables .*'steps'"):
        load_grid(_grid(tmp_path, 'variant = [{name = "x", tables = "loose.toml"}]'))


def test_grid_cli_plan_and_refusals(tmp_path, capsys):
    path = _grid(tmp_path, '"recipe.n_autonomous_kept" = [2, 1]')
    assert experiment_main([str(path), "--plan"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "c000 n_autonomous_kept=2: runs every stage; snapshots after: eval-0",
        "c001 n_autonomous_kept=1: forks after eval-0 of c000; snapshots after: -",
    ]
    (tmp_path / "bad.toml").write_text('[experiment]\nname = "g"\n')
    assert experiment_main([str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "experiment.base" in capsys.readouterr().err
    assert experiment_main(["report", str(tmp_path / "nothing")]) == 2


def test_cell_configs_round_trip_through_toml():
    data = _base()
    data["data"] = {"weights": {"human": 0.25, "auto nomous": 0.75}, "sources": ["human"]}
    data["x"] = {
        "f": float("inf"),
        "s": 'quote " and \\ backslash, an emoji 🙂 and a tab\t',  # json.dumps wrote \\ud83d
        "b": False,
        "nested": {"deeper": {"k": [1, 2.5]}},
    }
    assert tomllib.loads(dump_toml(data)) == data


def _run_dir(root: Path, keys: dict[str, str], done: list[str]) -> Path:
    """A run directory as the conductor leaves one: state, an episode, an index with rows."""
    (root / "store" / "episodes" / "Lift").mkdir(parents=True)
    (root / "store" / "episodes" / "Lift" / "e1.mcap").write_bytes(b"mcap bytes")
    db = sqlite3.connect(str(root / "store" / "index.sqlite"))
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("CREATE TABLE t (x)")
    db.execute("INSERT INTO t VALUES (1), (2)")
    db.commit()
    (root / "logs").mkdir()
    (root / "logs" / "store.log").write_text("x")
    state = {
        "run_id": "r-1",
        "config_hash": "h0",
        "stages": {s: {"wall_s": 1} for s in done},
        "stage_keys": {s: keys[s] for s in done},
    }
    (root / "state.json").write_text(json.dumps(state, sort_keys=True))
    db.close()
    return root


def test_fork_copies_a_prefix_and_refuses_anything_else(tmp_path):
    keys = stage_keys(_base(), STAGES)
    src = _run_dir(tmp_path / "src", keys, ["human", "train-0", "eval-0"])
    db = sqlite3.connect(str(src / "store" / "index.sqlite"))  # the store still has it open
    db.execute("INSERT INTO t VALUES (3)")
    db.commit()
    snap = tmp_path / "shared" / "k"
    copy_run(src, snap)
    assert not (snap / "logs").exists() and not list(snap.rglob("*-wal"))
    with pytest.raises(FileExistsError):
        copy_run(src, snap)
    got = (
        sqlite3.connect(str(snap / "store" / "index.sqlite")).execute("SELECT x FROM t").fetchall()
    )
    assert sorted(got) == [(1,), (2,), (3,)]  # the backup holds what the WAL held
    mcap = snap / "store" / "episodes" / "Lift" / "e1.mcap"
    assert os.stat(mcap).st_ino == os.stat(src / "store/episodes/Lift/e1.mcap").st_ino  # linked

    out = tmp_path / "cell"
    assert fork(snap, out, keys, "h1") == ["human", "train-0", "eval-0"]
    state = json.loads((out / "state.json").read_text())
    assert state["config_hash"] == "h1" and state["run_id"] == "r-1"
    other = _base()
    other["recipe"]["n_human"] = 9  # another human stage: the snapshot is not this run's prefix
    with pytest.raises(ValueError, match="stage eval-0 was made from other inputs"):
        fork(snap, tmp_path / "c2", stage_keys(other, STAGES), "h2")
    with pytest.raises(ValueError, match="not empty"):
        fork(snap, out, keys, "h1")
    gap = _run_dir(tmp_path / "gap", keys, ["human", "eval-0"])
    with pytest.raises(ValueError, match="not the first stages"):
        fork(gap, tmp_path / "c3", keys, "h3")
    with pytest.raises(ValueError, match="no readable state.json"):
        fork(tmp_path / "missing", tmp_path / "c4", keys, "h4")


def _report(path: Path, outcomes0: list[int], outcomes: list[int], human_s: float) -> None:
    def ev(o: list[int]) -> dict:
        k = sum(o)
        return {
            "successes": k,
            "trials": len(o),
            "success_rate": k / len(o),
            "ci95": [0.0, 1.0],
            "trial_seeds": list(range(100, 100 + len(o))),
            "outcomes": o,
        }

    path.mkdir(parents=True)
    rep = {
        "run_id": "r",
        "policies": [
            {
                "round": 0,
                "version": "v0",
                "evaluation": ev(outcomes0),
                "data": {"human": 4, "autonomous": 0},
            },
            {
                "round": 1,
                "version": "v1",
                "algorithm": "diffusion",
                "evaluation": ev(outcomes),
                "data": {"human": 4, "autonomous": 2},
            },
        ],
        "effort": {"human_demo_s": human_s, "operator_s": 0.0, "resets": 3, "wall_s": 9.0},
    }
    (path / "report.json").write_text(json.dumps(rep))


def test_results_pair_each_cell_with_the_baseline_and_spread_over_seeds(tmp_path):
    axes = {"recipe.n_autonomous_kept": [2, 8], "train.seed": [0, 1]}
    cells = [
        {"id": f"c00{i}", "axes": {"recipe.n_autonomous_kept": n, "train.seed": s}}
        for i, (n, s) in enumerate([(2, 0), (2, 1), (8, 0), (8, 1)])
    ]
    (tmp_path / "experiment.json").write_text(
        json.dumps({"name": "g", "axes": axes, "baseline": 0, "sharing": True, "cells": cells})
    )
    _report(tmp_path / "cells" / "c000", [0, 0, 1, 0], [0, 1, 1, 0], 60.0)
    _report(tmp_path / "cells" / "c001", [0, 0, 1, 0], [1, 1, 1, 0], 60.0)
    _report(tmp_path / "cells" / "c002", [0, 0, 1, 0], [1, 1, 1, 1], 60.0)  # c003 unfinished
    res = results.write(tmp_path)
    c0, c1, c2, c3 = res["cells"]
    assert res["done"] == 3 and not c3["done"] and "vs_baseline" not in c0
    assert c2["vs_baseline"]["table"] == {
        "both": 2,
        "only_second": 2,
        "only_first": 0,
        "neither": 0,
    }
    assert c2["vs_baseline"]["difference"] == 0.5 and c2["success_per_human_minute"] == 1.0
    assert c1["final"]["successes"] == 3 and c1["round0"]["successes"] == 1
    assert c1["vs_round0"]["table"] == {"both": 1, "only_second": 2, "only_first": 0, "neither": 1}
    groups = {g["axes"]["recipe.n_autonomous_kept"]: g for g in res["seed_groups"]}
    assert (
        groups[2]["n_seeds"] == 2
        and groups[2]["mean"] == 0.625
        and groups[2]["sd"] == pytest.approx(0.1768, abs=1e-4)
    )
    assert groups[8]["n_seeds"] == 1 and groups[8]["sd"] is None
    lo, hi = groups[2]["mean_ci95"]  # t with 1 dof: 0.625 -+ 12.706 * 0.1768 / sqrt 2
    assert lo == pytest.approx(0.625 - 1.5885, abs=1e-3) and hi == pytest.approx(
        0.625 + 1.5885, abs=1e-3
    )
    assert groups[8]["mean_ci95"] is None
    vs = groups[8]["vs_first"]  # one paired seed: no interval, no equivalence claim
    assert vs["seeds"] == 1 and vs["mean_diff"] == 0.5 and vs["verdict"] == "not resolved"
    md = (tmp_path / "results.md").read_text()
    assert "| c003 | 8 | 1 | not finished |" + " |" * 7 in md and "## Over training seeds" in md
    assert "+0.50 [" in md and (tmp_path / "success.png").stat().st_size > 1000


def test_over_seeds_no_effect_needs_an_equivalence_test():
    """Issue 40: an interval that contains 0 is "not resolved", not "no effect"; equivalence
    needs TOST at the stated margin; a mean difference whose t-interval excludes 0 differs."""
    from autoil.results.stats import mean_t_interval, over_seeds_verdict, tost_p

    wide = [0.10, -0.08, 0.02]  # sd 0.09, n 3: the interval is about +-0.22
    assert over_seeds_verdict(wide) == "not resolved" and tost_p(wide) > 0.05
    tight = [0.01, -0.01, 0.00, 0.02, -0.02]
    assert over_seeds_verdict(tight) == "equivalent" and tost_p(tight) < 0.05
    assert over_seeds_verdict([0.20, 0.22, 0.18, 0.21]) == "differ"
    mean, lo, hi = mean_t_interval([0.11, 0.03, 0.19])  # the "helps mildly" numbers
    assert mean == pytest.approx(0.11) and lo < 0 < hi  # about [-0.09, +0.31]
    assert mean_t_interval([0.5]) is None and tost_p([0.1]) is None


def test_results_compare_cells_on_each_evaluation_variant(tmp_path):
    """A grid whose runs evaluate on variants (recipe.eval_variants) gets an out-of-distribution
    table: each cell's final policy per variant, paired with its round 0 and the baseline cell
    on that variant's trials; guided human seconds count as human effort."""
    spec = "object_xy_scale=1.5"
    cells = [{"id": f"c00{i}", "axes": {"variant": n}} for i, n in enumerate(("ID", "OOD"))]
    (tmp_path / "experiment.json").write_text(
        json.dumps(
            {
                "name": "g",
                "axes": {"variant": ["ID", "OOD"]},
                "baseline": 0,
                "sharing": True,
                "cells": cells,
            }
        )
    )
    for cid, final_ood in (("c000", [0, 1, 0, 0]), ("c001", [1, 1, 1, 0])):
        _report(tmp_path / "cells" / cid, [0, 0, 1, 0], [0, 1, 1, 0], 60.0)
        path = tmp_path / "cells" / cid / "report.json"
        rep = json.loads(path.read_text())
        for p, o in zip(rep["policies"], ([0, 0, 0, 0], final_ood)):
            p["evaluation"]["variants"] = {
                spec: {
                    "successes": sum(o),
                    "trials": 4,
                    "success_rate": sum(o) / 4,
                    "ci95": [0.0, 1.0],
                    "trial_seeds": [100, 101, 102, 103],
                    "outcomes": o,
                }
            }
        rep["effort"]["guided_human_demo_s"] = 60.0
        path.write_text(json.dumps(rep))
    res = results.write(tmp_path)
    c0, c1 = res["cells"]
    v = c1["variants"][spec]
    assert v["final"]["successes"] == 3 and v["vs_round0"]["difference"] == 0.75
    assert v["vs_baseline"]["table"] == {"both": 1, "only_second": 2, "only_first": 0, "neither": 1}
    assert "vs_baseline" not in c0["variants"][spec] and c1["human_s"] == 120.0
    md = (tmp_path / "results.md").read_text()
    assert "## Out of distribution" in md and f"| c001 | OOD | `{spec}` | 0.75" in md


def test_run_refuses_a_stage_it_lacks_and_a_foreign_snapshot(tmp_path, capsys):
    from autoil.commands.run_cmd import main as run_main

    assert (
        run_main(
            [
                str(TINY),
                "--out",
                str(tmp_path / "a"),
                "--snapshot-after",
                f"collect-2={tmp_path / 's'}",
            ]
        )
        == 2
    )
    assert "collect-2: not a stage of this run" in capsys.readouterr().err
    assert run_main([str(TINY), "--out", str(tmp_path / "b"), "--snapshot-after", "eval-0"]) == 2
    assert "expected STAGE=DIR" in capsys.readouterr().err
    other = _base()
    other["recipe"]["n_human"] = 9
    snap = _run_dir(tmp_path / "snap", stage_keys(other, STAGES), ["human"])
    assert run_main([str(TINY), "--out", str(tmp_path / "c"), "--fork-from", str(snap)]) == 2
    assert "stage human was made from other inputs" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()  # nothing made


def test_a_resumed_snapshot_owner_owes_only_the_snapshots_it_has_not_left(tmp_path):
    """The data-scales grid's c000 failed in round 1 after leaving its eval-0 snapshot; its
    resume (the same --snapshot-after) must go on, not refuse to snapshot a stage it is past."""
    from autoil.recipe.config import RecipeError
    from autoil.recipe.keys import snapshots_owed

    done = STAGES[:4]  # through collect-1
    left, missing = tmp_path / "left", tmp_path / "missing"
    left.mkdir()
    assert snapshots_owed({"eval-0": left}, done) == []
    assert snapshots_owed({"collect-1": missing}, done) == ["collect-1"]  # crashed in between
    with pytest.raises(RecipeError, match="can no longer be snapshotted"):
        snapshots_owed({"eval-0": missing}, done)


class _FakeCells:
    """GridRunner with each cell a tiny Python process instead of ``autoil run``: it makes its
    run's state.json, then fails, or leaves the snapshots asked of it and writes a report."""

    SCRIPT = """
import json, os, sys, time
run, snaps, fail = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3] == "1"
os.makedirs(run, exist_ok=True)
open(os.path.join(run, "state.json"), "w").write("{}")
time.sleep(0.3)
if fail:  # before its snapshots: the cells forking from them cannot start
    sys.exit(5)
for d in snaps:
    os.makedirs(d, exist_ok=True)
open(os.path.join(run, "report.json"), "w").write("{}")
"""


def _fake_runner(grid, out, fail=(), jobs=1, log=None, resume=False):
    from autoil.experiment.runner import GridRunner

    class Runner(GridRunner):
        def command(self, i):
            log.append(("start", i, super().command(i)))
            snaps = [str(self.snapshot_dir(k)) for k in self.snaps.get(i, {}).values()]
            return [
                sys.executable,
                "-c",
                _FakeCells.SCRIPT,
                str(self.run_dir(i)),
                json.dumps(snaps),
                "1" if i in fail else "0",
            ]

    return Runner(grid, out, jobs=jobs, resume=resume)


def test_runner_schedules_forks_after_their_snapshot_and_stops_only_their_dependents(
    tmp_path, monkeypatch
):
    import autoil.experiment.runner as runner_mod

    monkeypatch.setattr(runner_mod, "POLL_S", 0.05)
    grid = load_grid(_grid(tmp_path, '"train.seed" = [0, 1]\n"recipe.n_autonomous_kept" = [2, 1]'))
    log: list = []
    # c002 (the seed-1 owner) fails: c003, which forks from its snapshot, cannot start; c001 runs
    failed = _fake_runner(grid, tmp_path / "x", fail={2}, jobs=2, log=log).run()
    assert sorted(failed) == [2, 3]
    started = [i for _, i, _ in log]
    assert started[0] == 0 and set(started) == {0, 1, 2}  # c003 never started
    cmd1 = next(c for _, i, c in log if i == 1)
    assert "--fork-from" in cmd1 and "--resume" not in cmd1
    prog = json.loads((tmp_path / "x" / "progress.json").read_text())
    assert prog["done"] == ["c000", "c001"] and sorted(prog["failed"]) == ["c002", "c003"]
    # --resume: c002 (it has a state.json) resumes, then c003 forks from the snapshot it leaves
    log.clear()
    with pytest.raises(ConfigError, match="already holds an experiment"):
        _fake_runner(grid, tmp_path / "x", log=log)
    assert _fake_runner(grid, tmp_path / "x", log=log, resume=True).run() == []
    assert [i for _, i, _ in log] == [2, 3]
    assert "--resume" in log[0][2] and "--fork-from" in log[1][2]


@pytest.mark.parametrize("recorded", [True, False])
def test_the_study_layout_follows_the_grid_files_axis_order(tmp_path, recorded):
    # n_human is the first axis in the file, so it must be the rows even though JSON sorts it last
    axes = {"recipe.n_autonomous_kept": [5, 20], "recipe.n_human": [3, 8]}
    cells = [
        {"id": f"c00{i}", "axes": {"recipe.n_human": h, "recipe.n_autonomous_kept": k}}
        for i, (h, k) in enumerate([(3, 5), (3, 20), (8, 5), (8, 20)])
    ]
    man = {"name": "g", "axes": axes, "baseline": 0, "sharing": True, "cells": cells}
    if recorded:
        man["axis_order"] = ["recipe.n_human", "recipe.n_autonomous_kept"]
    else:  # an older manifest: the order comes from the grid.toml copied beside it
        (tmp_path / "grid.toml").write_text(
            '[axes]\n"recipe.n_human" = [3, 8]\n"recipe.n_autonomous_kept" = [5, 20]\n'
        )
    (tmp_path / "experiment.json").write_text(json.dumps(man, sort_keys=True))
    for i, o in enumerate(([0, 1], [1, 1], [0, 0], [1, 0])):
        _report(tmp_path / "cells" / f"c00{i}", [0, 0], o, 60.0)
    res = results.write(tmp_path)
    assert list(res["axes"]) == ["recipe.n_human", "recipe.n_autonomous_kept"]
    md = (tmp_path / "results.md").read_text()
    assert "## recipe.n_human (rows) by recipe.n_autonomous_kept (columns)" in md
    assert (
        "| recipe.n_human | 5 | 20 |" in md
        and "| cell | recipe.n_human | recipe.n_autonomous_kept |" in md
    )
    row3 = next(line for line in md.splitlines() if line.startswith("| 3 | "))
    assert row3.startswith("| 3 | 0.50 [") and "(2/2)" in row3  # c000 then c001
