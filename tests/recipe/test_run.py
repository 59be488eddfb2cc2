"""``autoil run`` end to end at toy size: every service as a real process on loopback, the run
killed (-9) during round 1 and resumed without redoing round 0, the report checked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO

TINY = REPO / "tests" / "recipe" / "tiny_recipe.toml"


def _run(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")
    return subprocess.Popen([sys.executable, "-m", "autoil.cli", "run", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip


def _wait_for(proc: subprocess.Popen, text: str, timeout_s: float) -> str:
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        if text in line:
            return "".join(seen)
    proc.kill()
    raise AssertionError(f"never printed {text!r}:\n{''.join(seen)[-4000:]}")


def test_kill_during_round_1_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = _run(str(TINY), "--out", str(out))
    _wait_for(first, "stage collect-1: started", timeout_s=300)
    time.sleep(3)  # round 1's cells are collecting
    os.kill(first.pid, signal.SIGKILL)
    first.wait(10)
    before = json.loads((out / "state.json").read_text())
    assert set(before["stages"]) == {"human", "train-0", "eval-0"}
    time.sleep(2)  # the children got SIGTERM with their parent's death

    again = _run(str(TINY), "--out", str(out))  # without --resume: refused, nothing touched
    assert again.wait(60) == 3 and "--resume" in again.stdout.read()

    resumed = _run(str(TINY), "--out", str(out), "--resume")
    log = _wait_for(resumed, "report:", timeout_s=400)
    assert resumed.wait(30) == 0, log
    assert "resuming" in log and "stage human: started" not in log
    assert "stage train-0: started" not in log and "stage eval-0: started" not in log

    state = json.loads((out / "state.json").read_text())
    for stage in ("human", "train-0", "eval-0"):  # round 0 untouched
        assert state["stages"][stage] == before["stages"][stage]
    learner_log = (out / "logs" / "learner.log").read_text()
    trained = [x for x in learner_log.splitlines() if "training dp-tiny on" in x]
    assert sum("-train-0-" in x for x in trained) == 1, trained  # round 0 trained once
    assert sum("-train-1-" in x for x in trained) >= 1

    rep = json.loads((out / "report.json").read_text())
    assert rep["schema"] == 1 and [p["round"] for p in rep["policies"]] == [0, 1]
    r0, r1 = rep["policies"]
    assert r0["data"]["human"] == 4 and r0["data"]["autonomous"] == 0
    assert r1["data"]["human"] == 4 and r1["data"]["autonomous"] == 2 and r1["mode"] == "finetune"
    for p in (r0, r1):
        ev = p["evaluation"]
        assert ev["trials"] == 2 and 0 <= ev["successes"] <= 2 and len(ev["episode_ids"]) == 2
        assert 0.0 <= ev["ci95"][0] <= ev["success_rate"] <= ev["ci95"][1] <= 1.0
    e = rep["effort"]
    assert e["human_demos"] == 4 and e["human_demo_s"] > 0 and e["autonomous_rollouts"] >= 2
    assert e["resets"] >= 6 and e["compute_s"] > 0 and "operator_interventions" in e
    assert rep["config"]["recipe"]["n_human"] == 4 and "[recipe]" in rep["config"]["toml"]
    md = (out / "report.md").read_text()
    assert "| `" + r1["version"] + "` | 1 | finetune | 4 | 2" in md
    assert (out / "success_per_round.png").stat().st_size > 1000
    assert (out / "data_per_round.png").stat().st_size > 1000
    assert (out / "initial_states.png").exists() and (out / "trajectories.png").exists()

    # every id in the report is an episode in the store
    listing = subprocess.run([sys.executable, "-m", "autoil.cli", "episodes", "list", "--root",
                              str(out / "store"), "--json"], cwd=REPO, capture_output=True,
                             text=True, check=True)  # fmt: skip
    stored = {json.loads(x)["episode_id"] for x in listing.stdout.splitlines() if x.strip()}
    for p in (r0, r1):
        assert set(p["data"]["human_ids"] + p["data"]["autonomous_ids"]) <= stored
        assert set(p["evaluation"]["episode_ids"]) <= stored


@pytest.mark.parametrize("problem", ["missing", "bad"])
def test_bad_config_is_a_clear_error(tmp_path: Path, problem: str) -> None:
    path = tmp_path / "c.toml"
    if problem == "bad":
        path.write_text(TINY.read_text().replace('filter = "all"', 'filter = "some"'))
    proc = _run(str(path), "--out", str(tmp_path / "o"))
    text = proc.communicate(timeout=60)[0]
    assert proc.returncode == 2
    assert ("no such config file" in text) if problem == "missing" else ("recipe.filter" in text)


def test_human_demos_from_a_robomimic_file(tmp_path: Path) -> None:
    """recipe.human = "robomimic": the file's demos are imported over the bus as the run's
    human demonstrations (relative paths resolved against the caller's directory)."""
    from actors import demo
    from autoil.episodes_cmd import main as episodes_main
    from episodes.format import read_episode, write_episode
    from replay_store.config import Layout

    assert demo.main(["--env", "Lift", "--episodes", "3", "--out", str(tmp_path / "demos"),
                      "--max-steps", "60"]) == 0  # fmt: skip
    layout = Layout(tmp_path / "root")  # an offline store root of those demos
    for path in (tmp_path / "demos").glob("*.mcap"):
        ep = read_episode(path)
        write_episode(layout.episode(ep.meta.task, ep.meta.episode_id), ep)
    layout.make_dirs()
    assert episodes_main(["reindex", "--root", str(tmp_path / "root")]) == 0
    assert episodes_main(["export", "--root", str(tmp_path / "root"), "--format", "robomimic",
                          "--out", str(tmp_path / "lift.hdf5")]) == 0  # fmt: skip
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY.read_text().replace("rounds = 1", "rounds = 0").replace(
        'name = "tiny"', 'name = "tiny"\nhuman = "robomimic"\nhuman_file = "lift.hdf5"'))
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")
    res = subprocess.run([sys.executable, "-m", "autoil.cli", "run", str(cfg), "--out", "run"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    (p0,) = rep["policies"]
    assert p0["data"]["human"] == 3 and p0["evaluation"]["trials"] == 2
    assert rep["effort"]["human_demos"] == 3
