"""``autoil run`` with ``recipe.human = "robomimic"``: a robomimic HDF5 file as the human
demonstrations (its own module, so a parallel worker can run it beside the resume test)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.recipe.test_run import TINY


@pytest.mark.long  # a second whole recipe run (~100 s): test_run.py is make test's end to end
def test_human_demos_from_a_robomimic_file(tmp_path: Path) -> None:
    """recipe.human = "robomimic": the file's demos are imported over the bus as the run's
    human demonstrations (relative paths resolved against the caller's directory)."""
    from actors import demo
    from autoil.commands.episodes_cmd import main as episodes_main
    from episodes.format import read_episode, write_episode
    from replay_store.config import Layout

    # in the tiny recipe's action space (absolute targets): a file of delta demos is refused
    # up front (tests/autoil/test_robomimic.py)
    assert (
        demo.main(
            [
                "--env",
                "Lift",
                "--episodes",
                "3",
                "--out",
                str(tmp_path / "demos"),
                "--max-steps",
                "60",
                "--action-space",
                "absolute",
            ]
        )
        == 0
    )
    layout = Layout(tmp_path / "root")  # an offline store root of those demos
    for path in (tmp_path / "demos").glob("*.mcap"):
        ep = read_episode(path)
        write_episode(layout.episode(ep.meta.task, ep.meta.episode_id), ep)
    layout.make_dirs()
    assert episodes_main(["reindex", "--root", str(tmp_path / "root")]) == 0
    assert (
        episodes_main(
            [
                "export",
                "--root",
                str(tmp_path / "root"),
                "--format",
                "robomimic",
                "--out",
                str(tmp_path / "lift.hdf5"),
            ]
        )
        == 0
    )
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        TINY.read_text()
        .replace("rounds = 1", "rounds = 0")
        .replace('name = "tiny"', 'name = "tiny"\nhuman = "robomimic"\nhuman_file = "lift.hdf5"')
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")
    res = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "run", str(cfg), "--out", "run"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    (p0,) = rep["policies"]
    assert p0["data"]["human"] == 3 and p0["evaluation"]["trials"] == 2
    assert rep["effort"]["human_demos"] == 3
