"""A store root of real robosuite episodes for the figure and view tests: scripted Lift
demonstrations as ``human`` and more scripted episodes recorded as ``autonomous`` (a lower
quality, so some fail), written in the store's layout ``ROOT/episodes/Lift/ID.mcap``."""

from __future__ import annotations

from pathlib import Path

from actors.collect import Collector, CollectorIdentity
from actors.demonstrators import DemoConfig
from actors.policies import ScriptedPolicy
from actors.recorder import ChunkPipe, EpisodeRecorder
from actors.runner import EpisodeLimits
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.sinks import DirectorySink


def build_store(
    root: Path,
    n_human: int,
    n_autonomous: int,
    *,
    cameras: tuple[str, ...] = (),
    auto_quality: float = 0.3,
    max_steps: int = 120,
) -> list[str]:
    """Collect the episodes into ``root``; returns their ids (human first)."""
    # soft resets: the figures and the viewer need varied starts, not a rebuilt model (a camera
    # cell's hard reset recompiles it and makes a new GL context: ~2.7 CPU-s each)
    cell = RobosuiteCell(
        SimCellConfig(task="Lift", cameras=cameras, horizon=max_steps, hard_reset=False)
    )
    pipe = ChunkPipe(DirectorySink(root / "episodes" / "Lift"))
    ids = []
    try:
        for source, n, quality, seed0 in (
            ("human", n_human, 0.95, 0),
            ("autonomous", n_autonomous, auto_quality, 1000),
        ):
            policy = ScriptedPolicy(
                "Lift",
                DemoConfig(quality=quality, seed=seed0, control_hz=cell.control_hz),
                cell.privileged,
            )
            collector = Collector(
                cell,
                policy,
                EpisodeRecorder(pipe, 50),
                CollectorIdentity(cell=f"{source[:4]}-0", source=source),
                EpisodeLimits(max_steps=cell.horizon, n_action_steps=1, n_obs_steps=1),
            )
            ids += [collector.run_one(seed=seed0 + i).episode_id for i in range(n)]
        pipe.flush()
    finally:
        pipe.close()
        cell.close()
    return ids
