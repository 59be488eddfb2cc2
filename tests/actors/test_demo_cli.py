"""``autoil demo`` as a user runs it: files the official mcap reader opens, with ground truth,
that ``autoil episodes replay --check`` reproduces exactly (the issue's "done means").

The two commands run through ``autoil.cli.main`` in the test's process (what ``autoil`` runs;
a fresh process would add ~10 CPU-s of imports and mesh compiling each); the argument error
runs as a real process, exit code and all."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from actors.sim.stages import parse_stages, stages_of
from autoil import cli
from episodes.format import read_meta
from tests.conftest import REPO


def autoil(*args: str, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "autoil.cli", *args],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=timeout_s,
    )


def official_metadata(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        reader = make_reader(f)
        records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        n_messages = sum(1 for _ in reader.iter_messages())
    assert n_messages > 0
    return records["episode"]


# success rates over 50 seeds per task: bench/demonstrator_success.py (RESULTS.md); here a few
@pytest.mark.parametrize(
    ("task", "n", "min_ok"),
    [("Lift", 3, 3), pytest.param("NutAssemblySquare", 5, 4, marks=pytest.mark.long)],
)
def test_demo_writes_replayable_successful_episodes(
    tmp_path: Path, task: str, n: int, min_ok: int, capsys
) -> None:
    assert cli.main(["demo", "--env", task, "--episodes", str(n), "--out", str(tmp_path)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == n == summary["episodes"]
    metas = [official_metadata(f) for f in files]
    assert all(m["source"] == "human" and m["task"] == task for m in metas)
    assert sum(m["env_success"] == "true" for m in metas) >= min_ok
    assert summary["successes"] == sum(m["env_success"] == "true" for m in metas)
    for f in files:  # staged success in every episode's metadata: a success passed every stage
        meta = read_meta(f)
        st = parse_stages(meta.extra["stages"])
        if meta.env_success:
            assert list(st) == list(stages_of(task)) and list(st.values()) == sorted(st.values())
    code = cli.main(["episodes", "replay", "--check", "--json", *map(str, files[:2])])
    out = capsys.readouterr()
    assert code == 0, out.out + out.err[-2000:]
    reports = [json.loads(line) for line in out.out.splitlines()]
    assert len(reports) == 2 and all(r["max_deviation"] < 1e-6 for r in reports)


def test_demo_needs_a_destination() -> None:
    out = autoil("demo", "--env", "Lift", "--episodes", "1")
    assert out.returncode == 2 and "--out" in out.stderr


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["demo", "--env", "Lfit", "--episodes", "1", "--out", "OUT"], "did you mean Lift?"),
        (
            ["demo", "--env", "Lift", "--episodes", "-1", "--out", "OUT"],
            "--episodes must be >= 0, got -1",
        ),
        (
            [
                "actor",
                "--env",
                "Lfit",
                "--cell",
                "c0",
                "--spool",
                "OUT",
                "--connect",
                "tcp/127.0.0.1:9",
            ],
            "did you mean Lift?",
        ),
        (
            ["actor", "--env", "Lift", "--cell", "c0", "--episodes", "-2", "--spool", "OUT"],
            "--episodes must be >= 0",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(
    tmp_path: Path, argv: list[str], message: str
) -> None:
    """A misspelled task printed robosuite's traceback and left an empty output folder or spool;
    ``--episodes -1`` succeeded. Now: one line on stderr, exit 2, nothing made."""
    out = autoil(*[str(tmp_path / "out") if a == "OUT" else a for a in argv])
    assert out.returncode == 2, out.stderr[-2000:]
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"autoil {argv[0]}: ") and message in line, line
    assert not (tmp_path / "out").exists()
