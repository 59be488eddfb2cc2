"""RobotCell against a simulated robot driver process that speaks the documented contract."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from actors.recorder import ChunkPipe, EpisodeRecorder
from actors.robot.cell import RobotCell, RobotLost
from actors.runner import EpisodeLimits, run_episode
from actors.sinks import DirectorySink
from bus.config import BusConfig
from bus.messages import EpisodeMeta, RobotEStopRelease
from bus.session import Bus
from episodes.format import read_episode
from tests.conftest import Procs, free_port


class PushX:
    """Per-step policy: move +x at half speed, gripper closed."""

    def reset(self) -> None:
        pass

    def predict_action(self, obs_history: list) -> np.ndarray:
        return np.array([[0.5, 0, 0, 0, 0, 0, 1.0]], dtype=np.float32)


def test_episode_on_a_simulated_robot(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    driver = procs.start(
        "-m",
        "actors.robot.sim_driver",
        "--cell",
        "arm-0",
        "--hz",
        "50",
        "--listen",
        ep,
        wait_for="sim robot",
    )
    with Bus(BusConfig(connect=(ep,)), "actor", "arm-0") as bus:
        cell = RobotCell(bus, "arm-0", control_hz=50, timeout_s=0.5)
        cell.wait_ready(10)
        start = np.array(cell.get_obs()["eef_pos"])
        pipe = ChunkPipe(DirectorySink(tmp_path))
        rec = EpisodeRecorder(pipe, chunk_steps=10)
        rec.begin("robot-ep-1")
        t0 = time.monotonic()
        out = run_episode(cell, PushX(), rec, EpisodeLimits(max_steps=25, n_action_steps=1))
        wall = time.monotonic() - t0
        rec.finish(
            EpisodeMeta(
                episode_id="robot-ep-1",
                task="PushX",
                cell="arm-0",
                source="autonomous",
                n_steps=out.n_steps,
            ),
            None,
        )
        pipe.close()
        expected = 25 * 0.5 * 0.05  # every action applied once
        deadline, moved = time.monotonic() + 10, 0.0
        while time.monotonic() < deadline and abs(moved - expected) > 1e-4:
            moved = float(cell.get_obs()["eef_pos"][0] - start[0])  # the last ones may lag
        assert out.n_steps == 25 and out.env_success is None
        assert 0.25 < wall < 10.0  # paced by the robot's 50 Hz observations, not free-running
        assert moved == pytest.approx(expected, abs=1e-4)
        episode = read_episode(tmp_path / "robot-ep-1.mcap")
        assert episode.steps.obs["eef_pos"].shape == (25, 3)
        assert np.all(np.diff(episode.steps.t_ns) > 0)

        cell.estop("test")
        with pytest.raises(RobotLost, match="emergency stop"):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                cell.get_obs()
        bus.put(bus.keys.robot_estop_release(cell.cell), RobotEStopRelease(cell.cell, by="test"))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                cell.get_obs()
                break
            except RobotLost:
                time.sleep(0.05)
        driver.kill()
        with pytest.raises(RobotLost, match="silent"):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                cell.get_obs()


class _Bus:
    """What SimRobot needs of a bus, without a session: keys, no-op wiring, error counts."""

    def __init__(self) -> None:
        from bus.keys import Keys

        self.keys, self.errors = Keys("default"), []

    def subscribe(self, *_a: object, **_k: object) -> None:
        pass

    def publisher(self, *_a: object, **_k: object):
        return lambda _msg: None

    def count_error(self, code: str, where: str, detail: str) -> None:
        self.errors.append((code, detail))


def test_sim_driver_e_stop_is_released_only_by_the_operator_release() -> None:
    """``engage = false`` on the e-stop key releases nothing (whoever sends it); a release for
    another cell is refused; an engage for another cell is obeyed (failing safe); each is
    counted; the operator's release for this cell releases and names who released it."""
    from actors.robot.sim_driver import SimRobot
    from bus.messages import RobotEStop

    bus = _Bus()
    robot = SimRobot(bus, "arm-0", hz=50)  # type: ignore[arg-type]
    robot._on_estop("k", RobotEStop(cell="arm-0", engage=True))
    robot._on_estop("k", RobotEStop(cell="arm-0", engage=False, source="operator"))
    robot._on_estop("k", RobotEStop(cell="arm-9", engage=False, source="operator"))
    robot._on_release("k", RobotEStopRelease(cell="arm-9", by="mallory"))
    assert robot.estopped and [c for c, _ in bus.errors] == [
        "unauthorized",
        "cell_mismatch",
        "unauthorized",
        "cell_mismatch",
    ]
    robot._on_release("k", RobotEStopRelease(cell="arm-0", by="alice", reason="checked"))
    assert not robot.estopped and robot.released_by == "alice"
    robot._on_estop("k", RobotEStop(cell="arm-9", engage=True))
    assert robot.estopped and len(bus.errors) == 5
