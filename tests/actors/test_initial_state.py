"""InitialState: plain-type round trip and exact restore (same cell, fresh cell, fresh process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actors.sim.initial_state import InitialState
from actors.sim.replay import max_deviation, replay, replay_in_cell
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

CONFIG = SimCellConfig(task="Lift", seed=3)
N_STEPS = 40


@pytest.fixture(scope="module")
def recorded():
    """One episode of random actions: (cell, initial state, actions (N,7), states (N+1,S))."""
    cell = RobosuiteCell(CONFIG)
    cell.reset(seed=11)
    state = cell.capture_initial_state()
    actions = np.random.default_rng(0).uniform(-1, 1, (N_STEPS, 7))
    states = [cell.sim_state()]
    for a in actions:
        cell.exec_actions(a[None], np.zeros(1, dtype=np.int64))
        states.append(cell.sim_state())
    yield cell, state, actions, np.stack(states)
    cell.close()


def _plain(value) -> bool:
    if isinstance(value, np.ndarray):
        return value.dtype == np.float64
    return value is None or isinstance(value, (str, int))


def test_dict_round_trip(recorded):
    _, state, _, _ = recorded
    d = state.to_dict()
    assert all(_plain(v) for v in d.values())
    back = InitialState.from_dict(d)
    np.testing.assert_array_equal(back.flat_state, state.flat_state)
    np.testing.assert_array_equal(back.integration_state, state.integration_state)
    assert (back.task, back.model_xml, back.seed) == (state.task, state.model_xml, 11)
    assert not back.flat_state.flags.writeable
    with pytest.raises(ValueError):
        InitialState.from_dict({**d, "schema_version": 99})


def test_restore_same_cell_is_bit_identical(recorded):
    cell, state, actions, states = recorded
    cell.reset(seed=12)  # different model (cube size) and placement in between
    again = replay_in_cell(cell, state, actions)
    assert max_deviation(again, states) == 0.0


def test_restore_fresh_cell_is_exact(recorded):
    _, state, actions, states = recorded
    again = replay(
        SimCellConfig(task="Lift", seed=99), InitialState.from_dict(state.to_dict()), actions
    )
    assert again.shape == states.shape
    assert max_deviation(again, states) < 1e-6


def test_restore_in_fresh_process_is_exact(recorded, tmp_path: Path):
    _, state, actions, states = recorded
    d = state.to_dict()
    np.savez(
        tmp_path / "ep.npz", flat=d["flat_state"], integ=d["integration_state"], actions=actions
    )
    (tmp_path / "meta.json").write_text(
        json.dumps({"task": d["task"], "xml": d["model_xml"], "seed": d["seed"]})
    )
    script = f"""
import json, numpy as np
from actors.sim.initial_state import InitialState
from actors.sim.replay import replay
from actors.sim.robosuite_cell import SimCellConfig
z = np.load({str(tmp_path / "ep.npz")!r}); m = json.load(open({str(tmp_path / "meta.json")!r}))
s = InitialState(m["task"], z["flat"], m["xml"], m["seed"], z["integ"])
np.save({str(tmp_path / "out.npy")!r}, replay(SimCellConfig(task="Lift"), s, z["actions"]))
"""
    root = Path(__file__).resolve().parents[2]
    subprocess.run(
        [sys.executable, "-c", script],
        check=True,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        capture_output=True,
        timeout=120,
    )
    assert max_deviation(np.load(tmp_path / "out.npy"), states) < 1e-6


def test_restore_checks_task(recorded):
    _, state, _, _ = recorded
    cell = RobosuiteCell(SimCellConfig(task="Stack", hard_reset=False))
    try:
        with pytest.raises(ValueError):
            cell.reset(state)
    finally:
        cell.close()


def test_max_deviation_contract():
    a = np.zeros((3, 4))
    assert max_deviation(a, a[:2] + 1.0) == 1.0
    with pytest.raises(ValueError):
        max_deviation(a, np.zeros((3, 5)))
    with pytest.raises(ValueError):
        max_deviation(a, np.zeros((1, 4)))
