"""RobosuiteCell against the real robosuite (low-dim Lift, one small camera cell)."""

from __future__ import annotations

import numpy as np
import pytest

from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig, default_horizon
from autoil.core import Cell


@pytest.fixture(scope="module")
def lift_cell():
    cell = RobosuiteCell(SimCellConfig(task="Lift", hard_reset=False))
    yield cell
    cell.close()


@pytest.fixture(scope="module")
def camera_cell():
    cell = RobosuiteCell(
        SimCellConfig(task="Lift", cameras=("agentview",), camera_hw=(48, 48), hard_reset=False)
    )
    yield cell
    cell.close()


def _step(cell: RobosuiteCell, action: np.ndarray, n: int = 1) -> None:
    cell.exec_actions(np.tile(action, (n, 1)), np.zeros(n, dtype=np.int64))


def test_is_a_cell_with_spec(lift_cell):
    assert isinstance(lift_cell, Cell)
    assert lift_cell.action_dim == 7
    assert lift_cell.control_hz == 20.0
    assert lift_cell.horizon == default_horizon("Lift") == 200
    obs = lift_cell.reset(seed=0)
    spec = lift_cell.obs_spec
    assert {k: (v.shape, v.dtype.name) for k, v in obs.items()} == spec
    for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"):
        assert spec[key][1] == "float32"
    assert "robot0_proprio-state" not in spec and "object-state" not in spec
    _step(lift_cell, np.zeros(7), 2)
    assert {k: (v.shape, v.dtype.name) for k, v in lift_cell.get_obs().items()} == spec


def test_seeded_resets_repeat_and_differ(lift_cell):
    lift_cell.reset(seed=5)
    a = lift_cell.sim_state()
    lift_cell.reset(seed=6)
    b = lift_cell.sim_state()
    lift_cell.reset(seed=5)
    np.testing.assert_array_equal(lift_cell.sim_state(), a)
    assert np.abs(a - b).max() > 1e-3


def test_exec_actions_moves_and_validates(lift_cell):
    lift_cell.reset(seed=0)
    start = lift_cell.privileged()["eef_pos"]
    _step(lift_cell, np.array([0, 0, 1.0, 0, 0, 0, -1]), 5)
    assert lift_cell.privileged()["eef_pos"][2] > start[2] + 0.02
    assert lift_cell.steps == 5
    with pytest.raises(ValueError):
        lift_cell.exec_actions(np.zeros((1, 6)), np.zeros(1, dtype=np.int64))
    with pytest.raises(ValueError):
        lift_cell.exec_actions(np.full((1, 7), np.nan), np.zeros(1, dtype=np.int64))
    with pytest.raises(ValueError):
        lift_cell.exec_actions(np.zeros((2, 7)), np.zeros(1, dtype=np.int64))
    with pytest.raises(RuntimeError):
        _step(lift_cell, np.zeros(7), lift_cell.horizon)


def test_privileged_and_success(lift_cell):
    lift_cell.reset(seed=0)
    p = lift_cell.privileged()
    for key in ("eef_pos", "eef_quat", "gripper_qpos", "cube_pos", "cube_quat", "cube_size"):
        assert p[key].dtype == np.float64
    assert abs(np.linalg.norm(p["cube_quat"]) - 1.0) < 1e-9
    assert 0.019 < p["cube_size"][0] < 0.023
    assert lift_cell.env_success() is False


def test_images_upright_and_restorable(camera_cell):
    obs = camera_cell.reset(seed=0)
    img = obs["agentview_image"]
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    raw = camera_cell.env.sim.render(camera_name="agentview", width=48, height=48)
    np.testing.assert_array_equal(img, raw[::-1])  # robosuite's OpenGL rows flipped
    # agentview looks over the table at the robot: bright table at the bottom, robot on top
    assert img[-12:].mean() > img[:12].mean()
    state = camera_cell.capture_initial_state()
    _step(camera_cell, np.array([0.5, 0, 0, 0, 0, 0, 1.0]), 3)
    again = camera_cell.reset(state)
    np.testing.assert_array_equal(again["agentview_image"], img)


def test_hard_resets_with_a_camera_keep_the_pixels_and_leak_no_memory():
    """Each hard reset builds a new sim. With ``keep_render_context`` (the default) the render
    context is kept when the new model renders with it (Lift's cube-size draw), and the frames
    are pixel for pixel those of a new context per reset; without it each reset's old context
    must be released (a leak of ~250 MB per reset was measured before that fix). The two cells
    run one after the other: robosuite renders into whichever GL context is current."""
    import os

    def rss_mb() -> float:
        with open(f"/proc/{os.getpid()}/status") as f:
            return int(f.read().split("VmRSS:")[1].split()[0]) / 1024

    frames = {}
    for keep in (True, False):
        cell = RobosuiteCell(
            SimCellConfig(
                task="Lift", cameras=("agentview",), camera_hw=(32, 32), keep_render_context=keep
            )
        )
        try:
            for i in range(2):
                cell.reset(seed=i)
            before, frames[keep] = rss_mb(), []
            for i in range(3):  # the leak this guards against: ~750 MB over these 3
                cell.reset(seed=10 + i)
                _step(cell, np.array([0.4, -0.3, 0.2, 0, 0, 0, 1.0]), 2)
                frames[keep].append(cell.get_obs()["agentview_image"])
            grew = rss_mb() - before
            assert grew < 150, f"keep={keep}: grew {grew:.0f} MB over 3 hard resets"
            reused = cell._keeper.reused if keep else 0
            assert reused == (4 if keep else 0)  # the first: robosuite.make's model differs
        finally:
            cell.close()
    for i, (kept, new) in enumerate(zip(frames[True], frames[False])):
        assert kept.std() > 10, "a blank frame"
        np.testing.assert_array_equal(kept, new, err_msg=f"hard reset {i}")
