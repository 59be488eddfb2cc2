"""Results do not depend on where a trial ran: one config (tests/recipe/tiny_fleet.toml) run on
the two embedded local cells and on two fleet cells that join it, one of them killed in the
middle of an evaluation trial, gives the same episodes trial for trial: every human
demonstration, autonomous rollout and evaluation trial has the same actions and simulator states,
bit for bit (so the same successes, the same trained policies and the same report), on one
machine. Across CPU kinds floating point may differ; docs/recipe.md says what reproduces where.
``make test-long`` (two tiny recipes, ~2 min)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import Procs
from tests.recipe.test_fleet import FLEET, KILLED, Logged, lost_trial, run_fleet_with_a_kill


def trials_of(root: Path) -> dict[tuple[str, int, int], tuple[Any, ...]]:
    """{(source, round, seed): (success, steps, sha256 of actions and states)} of a store, the
    first committed episode of each trial (a duplicate is not the trial's)."""
    from episodes.format import read_episode

    eps = sorted(
        (read_episode(p) for p in root.joinpath("episodes").rglob("*.mcap")),
        key=lambda e: e.meta.ended_unix_ns,
    )
    out: dict[tuple[str, int, int], tuple[Any, ...]] = {}
    for e in eps:
        m, s = e.meta, e.steps
        digest = hashlib.sha256(s.actions.tobytes())
        if s.states is not None:
            digest.update(s.states.tobytes())
        out.setdefault(
            (m.source, m.round, int(m.seed)), (m.env_success, m.n_steps, digest.hexdigest())
        )
    return out


@pytest.mark.long
def test_per_trial_outcomes_do_not_depend_on_placement(
    tmp_path: Path, procs: Procs, port: int
) -> None:
    local_cfg = tmp_path / "local.toml"
    local_cfg.write_text(FLEET.read_text().replace('cells = "fleet"', 'cells = "local"'))
    local = Logged(tmp_path / "local.log", "run", str(local_cfg), "--out", str(tmp_path / "local"))
    assert local.proc.wait(420) == 0, local.text()[-4000:]
    fleet_dir = tmp_path / "fleet"
    fleet_dir.mkdir()
    got = run_fleet_with_a_kill(fleet_dir, procs, f"tcp/127.0.0.1:{port}")
    assert lost_trial(got["run"].text(), KILLED)

    a, b = trials_of(tmp_path / "local" / "store"), trials_of(got["root"])
    assert sorted(a) == sorted(b)
    assert sum(k[0] == "evaluation" for k in a) == 12 and sum(k[0] == "human" for k in a) == 4
    differ = [k for k in a if a[k] != b[k]]
    assert not differ, [(k, a[k], b[k]) for k in differ]

    rep_local = json.loads((tmp_path / "local" / "report.json").read_text())
    for p, q in zip(rep_local["policies"], got["report"]["policies"], strict=True):
        assert p["evaluation"]["trial_seeds"] == q["evaluation"]["trial_seeds"]
        assert p["evaluation"]["outcomes"] == q["evaluation"]["outcomes"]
        assert p["training"]["final_loss"] == q["training"]["final_loss"]
    assert rep_local["cells"]["mode"] == "local" and got["report"]["cells"]["mode"] == "fleet"
