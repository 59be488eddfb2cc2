"""``autoil run`` of tests/recipe/tiny_strategies.toml: every strategy of the study in one real
run (every service a process on loopback), checked in the store, the state and the report:

* the round's collection comes from the heavier cube (``collect_variant``);
* the failure-guided demonstrations start near that collection's failed rollouts' starts (fresh
  seeds, the cube within recipe.guided_radius_m of its failed pose) and train round 1, not 0;
* round 1 trains on the ensemble's weights (its sibling stored, not announced);
* both policies are evaluated on rho_0 and on the expanded ring, paired."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO

CONFIG = REPO / "tests" / "recipe" / "tiny_strategies.toml"


@pytest.mark.long  # a whole recipe run (~70 CPU-s); the strategies' unit tests are in make test
def test_every_strategy_in_one_run(tmp_path: Path) -> None:
    from episodes.format import read_episode

    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), MUJOCO_GL="egl")
    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "run", str(CONFIG), "--out", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-3000:]
    st = json.loads((out / "state.json").read_text())["stages"]
    eps = {ep.meta.episode_id: ep for ep in map(read_episode, (out / "store").rglob("*.mcap"))}

    def of(**want: str) -> list:
        return [
            e for e in eps.values() if all(e.meta.extra.get(k, "") == v for k, v in want.items())
        ]

    collected = [
        e
        for e in eps.values()
        if e.meta.source == "autonomous"
        and e.meta.round == 1
        and not e.meta.extra.get("collection")
    ]
    assert len(collected) == 3
    assert all(e.meta.extra["variant"] == "object_mass_scale=2" for e in collected)
    guided = st["guide-1"]
    failed = {e.meta.episode_id for e in collected if not e.meta.env_success}
    assert set(guided["targets"]) <= failed and guided["targets"]  # F = all: tags follow success
    guided_eps = of(collection="guided-1")
    assert len(guided_eps) == 2 and all(e.meta.source == "human" for e in guided_eps)
    starts = {f"ep-{t}" for t in guided["targets"]}
    assert all(e.meta.extra["reset_target"].split("-near-")[0] in starts for e in guided_eps)
    assert guided["reset_targets"] == {
        e.meta.episode_id: e.meta.extra["reset_target"] for e in guided_eps
    }
    assert guided["radius_m"] == 0.02
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
    from actors.sim.wire import from_wire

    cell = RobosuiteCell(SimCellConfig(task="Lift", object_mass_scale=2.0))
    try:
        for e in guided_eps:  # started *near* a failed rollout's start, as a new attempt
            src = eps[e.meta.extra["reset_target"].split("-near-")[0][3:]]
            assert e.initial_state.seed != src.initial_state.seed  # fresh noise: no replay
            assert not (e.initial_state.flat_state == src.initial_state.flat_state).all()
            cell.reset(from_wire(e.initial_state))
            near = np.array(cell.privileged()["cube_pos"][:2])
            cell.reset(from_wire(src.initial_state))
            assert np.linalg.norm(near - cell.privileged()["cube_pos"][:2]) <= 0.02 + 0.01
    finally:
        cell.close()
    acct = json.loads((out / "stages" / "guide-1" / "reset_accounting.json").read_text())
    cells = acct.get("cells", acct)
    assert sum(c["operator_requests"] for c in cells.values()) >= 2  # a person set each start
    ids = {e.meta.episode_id for e in guided_eps}
    assert ids <= set(st["train-1"]["human_ids"]) and not ids & set(st["train-0"]["human_ids"])
    ens = st["ensemble-1"]
    assert ens["versions"][0] == st["train-0"]["version"] and len(set(ens["versions"])) == 2
    assert st["train-1"]["metrics"]["novelty/ess"] > 0
    assert st["train-1"]["params"]["novelty_ensemble"] == ",".join(ens["versions"])
    for rnd in (0, 1):
        ev = st[f"eval-{rnd}"]["variants"]["object_xy_scale=2"]
        assert ev["trials"] == 2 and ev["trial_seeds"] == st[f"eval-{rnd}"]["trial_seeds"]
        assert all(
            eps[i].meta.extra["collection"] == "eval-object_xy_scale-2" for i in ev["episode_ids"]
        )
    assert (out / "novelty_round_1.png").is_file()  # the scores and weights, plotted
    md = (out / "report.md").read_text()
    for heading in (
        "## In and out of distribution",
        "## Failure-guided collection",
        "## Novelty reweighting",
        "round 1 vs round 0 on object_xy_scale=2",
    ):
        assert heading in md, heading
