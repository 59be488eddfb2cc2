"""Initial states drawn off rho_0 on a cell: rho'_0's ring (:func:`scale_objects`) and draws
near a stored state (:func:`near_state`), each re-settled and refreshed through the cell's public
reset path. Used by reset plans (actors.reset_exec), seeded collection with a variant
(actors.collect) and ``autoil eval --object-xy-scale``."""

from __future__ import annotations

from typing import Any

import numpy as np

from actors.sim import reset_skills as skills
from actors.sim.robosuite_cell import RobosuiteCell


def scale_objects(cell: RobosuiteCell, scale: float) -> None:
    """rho'_0: move each object's xy offset from its sampler's reference point into the ring
    between its placement box and that box x ``scale`` (``actors.sim.reset_skills.ring_offset``:
    uniform over the ring, never inside rho_0's box); re-settle (reset plans with the
    ``object_xy_scale`` variant, ``autoil eval --object-xy-scale``, collection with a variant).
    ``scale`` <= 1 is refused: the variant is out of distribution by definition."""
    from actors.sim.initial_state import settle

    env = cell.env
    for name, (ref, lo, hi) in skills.placement_ranges(env).items():
        start = skills.object_qpos_start(env, name)
        if start is None:
            continue
        qpos, centre = env.sim.data.qpos, ref[:2]
        offset = np.asarray(qpos[start : start + 2], dtype=np.float64) - centre
        qpos[start : start + 2] = centre + skills.ring_offset(offset, lo, hi, scale)
    settle(env)
    cell.reset(cell.capture_initial_state())  # public path: refreshes observations


def near_state(cell: RobosuiteCell, stored: Any, seed: int, radius: float) -> dict[str, np.ndarray]:
    """Draw a start near a stored initial state: read each active object's pose from the stored
    state (restored through the cell's checked path: data, never code), then a fresh rho_0 draw
    with ``seed`` (the robot's start, and the seed the episode's noise comes from), each object
    put at its stored pose plus a uniform xy offset in the disc of ``radius`` metres (drawn from
    ``seed``), re-settled. Returns {object: stored xy}. ``radius`` 0 keeps the stored poses."""
    from actors.sim.initial_state import settle

    if not 0 <= radius <= 0.5:
        raise ValueError(f"near radius {radius} m: 0 .. 0.5")
    env = cell.env
    cell.reset(stored)  # the stored state on the cell's own model (ForeignModel otherwise)
    poses = {}
    for name in skills.active_objects(env):
        start = skills.object_qpos_start(env, name)
        if start is not None:
            poses[name] = (start, np.array(env.sim.data.qpos[start : start + 7], np.float64))
    cell.reset(seed=seed)  # rho_0 with the new seed: the robot's start and the noise
    rng = np.random.default_rng([seed, 7])
    for _name, (start, pose) in poses.items():
        angle, r = rng.uniform(0.0, 2 * np.pi), radius * np.sqrt(rng.uniform())
        moved = pose.copy()
        moved[:2] += r * np.array([np.cos(angle), np.sin(angle)])
        env.sim.data.qpos[start : start + 7] = moved
    settle(env)
    cell.reset(cell.capture_initial_state())  # public path: refreshes observations
    return {name: pose[:2] for name, (_start, pose) in poses.items()}
