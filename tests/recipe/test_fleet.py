"""The recipe on cells that join it (``[recipe] cells = "fleet"``), on loopback, every part a real
process: store, success service and learner started on their own, ``autoil run --connect`` to
them, two cells started separately with ``autoil actor --join`` (a third under a taken id is
refused before it builds its simulator), one of them killed with SIGKILL while it runs an
evaluation trial. The run completes, the killed cell's trial runs again elsewhere, every
evaluation seed counts once, every episode a cell reported is in the store, and the report
names the cells that ran it.

The placement test (``make test-long``) runs the same config with local cells too and compares
every trial's episode bit for bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import REPO, Procs

FLEET = REPO / "tests" / "recipe" / "tiny_fleet.toml"
CELLS = ("cell-0", "cell-1")
KILLED = CELLS[-1]
"""The cell killed with SIGKILL while it runs an evaluation trial."""


def lost_trial(run_log: str, cell: str) -> bool:
    """Did the conductor put back ``cell``'s trial (its token gone, or its lease expired)?"""
    return f"{cell} is gone" in run_log or f"{cell}'s lease expired" in run_log


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")


class Logged:
    """``autoil ARGS`` with its output in a file (a pipe nobody reads would fill and block it)."""

    def __init__(self, log: Path, *args: str):
        self.log = log
        with log.open("w") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "autoil.cli", *args],
                cwd=REPO,
                env=_env(),
                stdout=f,
                stderr=subprocess.STDOUT,
            )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"{self.log.name} never printed {text!r}:\n{self.text()[-3000:]}"
                )
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def fleet_services(procs: Procs, tmp: Path, endpoint: str, config: Path = FLEET) -> Path:
    """Store, success service and learner of a fleet, each its own process; the store root."""
    root = tmp / "store"
    procs.store(root, endpoint)
    procs.start("-m", "autoil.cli", "success", "--connect", endpoint, wait_for="tagging")
    procs.learner(config, tmp / "learner", endpoint, timeout_s=60)
    return root


def join_args(cell: str, config: Path, spool: Path) -> list[str]:
    """``autoil actor --join`` for ``cell`` (bus flags to add)."""
    return [
        "actor",
        "--join",
        "--cell",
        cell,
        "--env",
        "Lift",
        "--config",
        str(config),
        "--spool",
        str(spool),
    ]


def join(tmp: Path, cell: str, endpoint: str, config: Path = FLEET, name: str = "") -> Logged:
    spool = tmp / f"spool-{name or cell}"
    return Logged(
        tmp / f"{name or cell}.log", *join_args(cell, config, spool), "--connect", endpoint
    )


def reported(logs: list[Logged]) -> set[str]:
    """Episode ids the cells printed as finished trials (``CELL: trial ID EPISODE ...``)."""
    out = set()
    for cell in logs:
        for line in cell.text().splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[1] == "trial":
                out.add(parts[3])
    return out


def status_shows_trials_and_progress(endpoint: str, timeout_s: float = 60.0) -> None:
    """``autoil status`` shows the recipe's stage and progress (a cell's current trial, which
    it shows too, lasts about a second here: tests/recipe/test_dispatch.py checks that line)."""
    deadline, seen = time.monotonic() + timeout_s, ""
    while time.monotonic() < deadline:
        seen = subprocess.run(
            [sys.executable, "-m", "autoil.cli", "status", "--connect", endpoint],
            cwd=REPO,
            env=_env(),
            capture_output=True,
            text=True,
            timeout=60,
        ).stdout
        cells = [x for x in seen.splitlines() if x.startswith("actor")]
        recipe = [x for x in seen.splitlines() if x.startswith("recipe") and "stage " in x]
        if cells and recipe and recipe[0].endswith("trials"):
            return
    raise AssertionError(f"autoil status never showed the cells and the stage:\n{seen}")


def run_fleet_with_a_kill(tmp: Path, procs: Procs, endpoint: str, config: Path = FLEET) -> dict:
    """The fleet run of this module's docstring; returns {report, state, root, cells, run}."""
    root = fleet_services(procs, tmp, endpoint, config)
    run = Logged(
        tmp / "run.log", "run", str(config), "--out", str(tmp / "run"), "--connect", endpoint
    )
    cells = [join(tmp, c, endpoint, config) for c in CELLS]
    try:
        for c in cells:
            c.wait_for("joining the recipe", 120)
        twin = join(tmp, "cell-0", endpoint, config, "twin")  # a second process, a taken id
        assert twin.proc.wait(120) == 2, twin.text()[-3000:]
        assert "is in use by another running actor" in twin.text()
        cells[-1].wait_for("running trial eval-0-", 300)  # mid-trial: it holds the lease
        cells[-1].proc.send_signal(signal.SIGKILL)
        status_shows_trials_and_progress(endpoint)
        assert run.proc.wait(420) == 0, run.text()[-5000:]
    finally:
        run.stop()
        for c in cells:
            c.stop()
    out = tmp / "run"
    return {
        "report": json.loads((out / "report.json").read_text()),
        "state": json.loads((out / "state.json").read_text()),
        "root": root,
        "cells": cells,
        "run": run,
    }


def test_a_fleet_recipe_runs_on_cells_that_join_and_survives_a_killed_cell(
    tmp_path: Path, procs: Procs, port: int
) -> None:
    endpoint = f"tcp/127.0.0.1:{port}"
    got = run_fleet_with_a_kill(tmp_path, procs, endpoint)
    rep, st, run = got["report"], got["state"], got["run"]
    assert lost_trial(run.text(), KILLED), run.text()[-4000:]
    assert st["stages"]["eval-0"]["placement"]["eval-0"]["reissued"] >= 1
    for p in rep["policies"]:  # every evaluation seed evaluated, each once
        ev = p["evaluation"]
        assert ev["trials"] == 6 and ev["trial_seeds"] == list(range(100_000, 100_006))
        assert len(set(ev["episode_ids"])) == 6
    assert rep["policies"][1]["data"] == rep["policies"][1]["data"] | {"human": 4, "autonomous": 2}
    assert rep["cells"]["mode"] == "fleet"
    assert "cell-0" in rep["cells"]["by_cell"] and set(rep["cells"]["by_cell"]) <= set(CELLS)
    assert all(v["cpu"] for v in rep["cells"]["by_cell"].values())
    assert "## Cells" in (tmp_path / "run" / "report.md").read_text()
    # nothing acknowledged is lost: every episode a cell finished is in the store
    stored = {p.stem for p in (got["root"] / "episodes").rglob("*.mcap")}
    missing = reported(got["cells"]) - stored
    assert not missing, missing


def test_fleet_cells_without_connect_say_how_to_join(tmp_path: Path) -> None:
    """``--cells fleet`` on a config of local cells: the embedded run starts its services and
    prints the command that adds a cell; with no cell it keeps saying so (it starts no local
    cells behind the user's back)."""
    local = tmp_path / "local.toml"
    local.write_text(FLEET.read_text().replace('cells = "fleet"', 'cells = "local"'))
    run = Logged(
        tmp_path / "run.log", "run", str(local), "--out", str(tmp_path / "run"), "--cells", "fleet"
    )
    try:
        run.wait_for("actor --join --cell CELL --env Lift", 120)
        run.wait_for("human: 4 trials for the fleet's cells (none yet)", 60)
        assert not list((tmp_path / "run" / "logs").glob("human-cell-*.log"))
    finally:
        run.stop()
