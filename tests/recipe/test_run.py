"""``autoil run`` and ``autoil experiment`` end to end at toy size: every service a real process
on loopback; a grid of two tiny recipes sharing round 0, one cell killed (-9) during its round 1
and resumed without redoing round 0, every report and the grid's tables checked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, read_until

TINY = REPO / "tests" / "recipe" / "tiny_recipe.toml"
GRID = REPO / "tests" / "recipe" / "tiny_grid.toml"


def _run(*args: str, command: str = "run") -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")
    return subprocess.Popen(
        [sys.executable, "-m", "autoil.cli", command, *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_for(proc: subprocess.Popen, text: str, timeout_s: float) -> str:
    seen: list[str] = []
    if read_until(proc, text, timeout_s, seen):
        return "".join(seen)
    proc.kill()
    raise AssertionError(f"never printed {text!r}:\n{''.join(seen)[-4000:]}")


def _wait_gone(marker: str, timeout_s: float) -> None:
    """Until no process has ``marker`` in its command line (the run's services, by their paths)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in Path("/proc").iterdir() if p.name.isdigit() and _cmdline_has(p, marker)]
        if not left:
            return
        time.sleep(0.2)
    raise AssertionError(f"processes of the killed run still alive: {[p.name for p in left]}")


def _cmdline_has(proc: Path, marker: str) -> bool:
    try:
        return marker in (proc / "cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return False


def _experiment(*args: str) -> subprocess.Popen:
    return _run(*args, command="experiment")


def _wait_in_file(path: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise AssertionError(f"{path} never had {text!r}")


def _pid_of(marker: str) -> int:
    (pid,) = [
        int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and _cmdline_has(p, marker)
    ]
    return pid


def _status(out: Path) -> str:
    """``autoil status --experiment OUT``'s line."""
    res = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "status", "--experiment", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    return res.stdout


def _wait_status(out: Path, text: str, timeout_s: float) -> None:
    deadline, line = time.monotonic() + timeout_s, ""
    while time.monotonic() < deadline:
        line = _status(out)
        if text in line:
            return
        time.sleep(0.5)
    raise AssertionError(f"autoil status --experiment never said {text!r}; last: {line}")


def test_grid_shares_round_0_and_resumes_a_cell_killed_in_round_1(tmp_path: Path) -> None:
    """``autoil experiment`` on the tiny grid: c000 runs the tiny recipe (pi_0 = DP, B = IDQL);
    c001 (one kept rollout instead of two) forks from c000's snapshot after eval-0, so pi_0 is
    trained once; c001's ``autoil run`` is killed -9 during its round 1, the grid says so (exit
    3), refuses to start again without --resume, and --resume finishes c001 without redoing
    its round 0. Then each cell's report and the grid's tables are checked."""
    out = tmp_path / "grid"
    first = _experiment(str(GRID), "--out", str(out))
    log = _wait_for(
        first, "cell c001 (n_autonomous_kept=1) started, forked after eval-0 of c000", 900
    )  # c000's whole recipe: ~2 min on 2 idle cores
    c001 = out / "cells" / "c001"
    _wait_in_file(out / "cells" / "c001.log", "stage collect-1: started", 120)
    _wait_status(out, "1/2 done, 1 running (c001 collect-1), 0 queued, 0 failed", 30)
    _wait_in_file(c001 / "logs" / "collect-1-cell-0.log", "autoil actor", 60)  # collecting
    os.kill(_pid_of(f"run\x00{out / 'cells' / 'c001.toml'}"), signal.SIGKILL)  # its conductor
    log += _wait_for(first, "results:", 120)
    assert first.wait(30) == 3 and "cell c001 FAILED" in log
    assert "cell c000 (n_autonomous_kept=2) done" in log
    line = _status(out)
    assert "1/2 done, 0 running, 0 queued, 1 failed" in line and "is not running: continue" in line
    before = json.loads((c001 / "state.json").read_text())
    assert set(before["stages"]) == {"human", "train-0", "eval-0"}
    _wait_gone(str(c001), timeout_s=60)  # the children got SIGTERM with their parent's death

    again = _experiment(str(GRID), "--out", str(out))  # without --resume: refused, nothing touched
    assert again.wait(60) == 2 and "--resume" in again.stdout.read()

    resumed = _experiment(str(GRID), "--out", str(out), "--resume")
    log = _wait_for(resumed, "results:", 600)
    assert resumed.wait(30) == 0, log
    assert "1 done, 1 to run" in log and "cell c001 (n_autonomous_kept=1) done" in log
    line = _status(out)
    assert "2/2 done, 0 running" in line and "not running" not in line
    cell_log = (out / "cells" / "c001.log").read_text()
    assert "forked from" in cell_log and "resuming" in cell_log
    for stage in ("human", "train-0", "eval-0"):  # never run by c001: c000's, shared
        assert f"stage {stage}: started" not in cell_log

    run = out / "cells" / "c000"
    state, state1 = (json.loads((d / "state.json").read_text()) for d in (run, c001))
    for stage in ("human", "train-0", "eval-0"):  # round 0 untouched, and the same in both
        assert state1["stages"][stage] == before["stages"][stage] == state["stages"][stage]
        assert state1["stage_keys"][stage] == state["stage_keys"][stage]
    assert state1["stage_keys"]["collect-1"] != state["stage_keys"]["collect-1"]
    learner_log = (run / "logs" / "learner.log").read_text()
    trained = [x for x in learner_log.splitlines() if "training dp-tiny on" in x]
    assert sum("-train-0-" in x for x in trained) == 1, trained  # round 0 trained once
    assert not any("-train-1-" in x for x in trained)  # algorithm B's learner trains round 1
    assert "training dp-tiny" not in (c001 / "logs" / "learner.log").read_text()  # not again
    b_log = (run / "logs" / "learner-b.log").read_text()
    assert any(
        "-train-1-" in x and "training idql-tiny on 6 episodes" in x for x in b_log.splitlines()
    ), b_log[-3000:]  # 4 human + both rollouts (F = all)
    b_log1 = (c001 / "logs" / "learner-b.log").read_text()
    assert any(
        "-train-1-" in x and "training idql-tiny on 5 episodes" in x for x in b_log1.splitlines()
    ), b_log1[-3000:]  # 4 human + its one rollout

    rep = json.loads((run / "report.json").read_text())
    rep1 = json.loads((c001 / "report.json").read_text())
    assert rep1["policies"][0] == rep["policies"][0]  # the same pi_0, evaluated once
    assert rep1["policies"][1]["data"]["autonomous"] == 1
    assert rep1["run_id"] == rep["run_id"]  # a fork carries the episodes' run id
    assert rep["schema"] == 1 and [p["round"] for p in rep["policies"]] == [0, 1]
    r0, r1 = rep["policies"]
    assert r0["data"]["human"] == 4 and r0["data"]["autonomous"] == 0
    assert r1["data"]["human"] == 4 and r1["data"]["autonomous"] == 2 and r1["mode"] == "scratch"
    assert (r0["algorithm"], r1["algorithm"]) == ("diffusion", "idql")
    assert r0["version"].startswith("dp-tiny-") and r1["version"].startswith("idql-tiny-")
    assert r1["policy"] == "idql-tiny" and rep["config"]["policy_b"]["num_samples"] == 4
    for p in (r0, r1):
        ev = p["evaluation"]
        assert ev["trials"] == 2 and 0 <= ev["successes"] <= 2 and len(ev["episode_ids"]) == 2
        assert 0.0 <= ev["ci95"][0] <= ev["success_rate"] <= ev["ci95"][1] <= 1.0
        assert ev["trial_seeds"] == r0["evaluation"]["trial_seeds"] and len(ev["outcomes"]) == 2
        assert sum(ev["outcomes"]) == ev["successes"]
        st = ev["stages"]  # staged success from every trial's metadata (actors.sim.stages)
        assert st["n"] == 2 and set(st) == {"n", "grasped", "lifted"}
        assert st["lifted"] == ev["successes"] and st["grasped"] >= st["lifted"]
    (cmp,) = rep["comparisons"]  # round 1 against round 0, paired on the same two seeds
    assert cmp["name"] == "round 1 vs round 0" and cmp["pairs"] == 2
    assert cmp["difference"] == pytest.approx(
        r1["evaluation"]["success_rate"] - r0["evaluation"]["success_rate"]
    )
    assert cmp["ci95"][0] <= cmp["difference"] <= cmp["ci95"][1]
    (col,) = rep["collection"]  # recipe.n_autonomous_kept = 2, F = all: one batch of 2
    assert (col["kept"], col["kept_for_training"], col["batches"]) == (2, 2, 1), col
    e = rep["effort"]
    assert e["human_demos"] == 4 and e["human_demo_s"] > 0 and e["autonomous_rollouts"] >= 2
    assert e["resets"] >= 6 and e["compute_s"] > 0 and "operator_interventions" in e
    assert rep["config"]["recipe"]["n_human"] == 4 and "[recipe]" in rep["config"]["toml"]
    md = (run / "report.md").read_text()
    assert "## Paired comparison" in md and "| round 1 vs round 0 | 2 |" in md
    assert "## Stages reached" in md and "| grasped | lifted |" in md
    assert "| `" + r1["version"] + "` | 1 | scratch | 4 | 2" in md and "| idql |" in md
    # what training applied and its loss curve, per policy; every setting, defaults included
    for p in (r0, r1):
        m = p["training"]["metrics"]
        assert m["train/bf16"] == 0.0 and m["train/compiled"] == 0.0 and "losses/tenth_10" in m
        assert f"| `{p['version']}` | {p['training']['steps']} | " in md.split("## Training")[1]
    assert "## Configuration" in md and "- `[train]` mode = " in md and 'bf16 = "auto"' in md
    assert (run / "success_per_round.png").stat().st_size > 1000
    assert (run / "data_per_round.png").stat().st_size > 1000
    assert (run / "initial_states.png").exists() and (run / "trajectories.png").exists()
    # every id in the report is an episode in the store
    listing = subprocess.run(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "episodes",
            "list",
            "--root",
            str(run / "store"),
            "--json",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    stored = {json.loads(x)["episode_id"] for x in listing.stdout.splitlines() if x.strip()}
    for p in (r0, r1):
        assert set(p["data"]["human_ids"] + p["data"]["autonomous_ids"]) <= stored
        assert set(p["evaluation"]["episode_ids"]) <= stored
    # absolute pose targets throughout ([actor] action_space): every stored episode, and both
    # policies' checkpoints (6-D rotations inside, cell actions out)
    from episodes.format import read_meta
    from episodes.meta_record import episode_action_space

    files = list((run / "store").rglob("*.mcap"))
    assert len(files) >= len(stored) and {
        episode_action_space(read_meta(f).extra) for f in files
    } == {"absolute"}
    sidecars = [json.loads(f.read_text()) for f in run.rglob("checkpoints/*.json")]
    assert {c["algorithm"] for c in sidecars} >= {"diffusion", "idql"}
    spaces = {
        (c["spec"]["action_space"], c["config"]["policy"]["action_rotation"]) for c in sidecars
    }
    assert spaces == {("absolute", "rotation_6d")}

    # the grid's tables, from the two reports; rebuilt alike by `autoil experiment report`
    res = json.loads((out / "results.json").read_text())
    assert res["done"] == 2 and res["baseline"] == "c000" and res["sharing"] is True
    c0, c1 = res["cells"]
    assert c0["final"] == {
        k: r1["evaluation"][k] for k in ("successes", "trials", "success_rate", "ci95")
    }
    assert c1["data"] == {"human": 4, "autonomous": 1} and c1["vs_baseline"]["pairs"] == 2
    assert c1["round0"] == c0["round0"] and c0["human_s"] > 0
    md = (out / "results.md").read_text()
    assert "| c001 | 1 | 1 | " in md and "| baseline |" in md and (out / "success.png").exists()
    assert "[trajectories](cells/c001/trajectories.png)" in md and c1["figures"]
    rebuilt = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "experiment", "report", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert rebuilt.returncode == 0 and "2/2 cells done" in rebuilt.stdout, rebuilt.stderr
    assert json.loads((out / "results.json").read_text())["cells"] == res["cells"]


@pytest.mark.parametrize("problem", ["missing", "bad"])
def test_bad_config_is_a_clear_error(tmp_path: Path, problem: str) -> None:
    path = tmp_path / "c.toml"
    if problem == "bad":
        path.write_text(TINY.read_text().replace('filter = "all"', 'filter = "some"'))
    proc = _run(str(path), "--out", str(tmp_path / "o"))
    text = proc.communicate(timeout=60)[0]
    assert proc.returncode == 2
    assert ("no such config file" in text) if problem == "missing" else ("recipe.filter" in text)
