"""The physical side of simulated reset primitives: pick-and-place, retrieval, trajectory replay,
and where a task's objects may validly start.

* :func:`place_skill` - a crisp scripted operator (the task's pick-and-place demonstrator at
  quality 1.0) that grasps the task's main object where the cell's observation says it is and puts
  it down at a target position, closed loop on the object's own position.
* :func:`placement_bounds` - per object, the xy box robosuite's placement sampler draws from
  (optionally scaled about the sampler's reference point: the ``object_xy_scale`` variant).
* :func:`load_trajectory` - a recorded trajectory: an ``.npy`` (T, Da) action array or an autoil
  episode ``.mcap`` whose actions are replayed open loop.
* :func:`pull_back` - instrumentation: put an object that left the workspace back at a reachable
  staging point (in a real cell: a tether, a tilting tray, a conveyor).

Only the main object of a task is moved by the skill (``MAIN_OBJECT``); tasks without a pick skill
(the square nut needs the handle grasp) have none and their motion primitives say so.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from actors.demonstrators.base import DemoConfig
from actors.demonstrators.can import CanDemonstrator
from actors.demonstrators.stack import PickPlaceDemonstrator, StackDemonstrator

RELEASE_ABOVE_M = 0.004
"""The object's centre is released this far above its resting height at the target."""


class _Place:
    """Mixin: release the object with its centre over ``self.target``."""

    target: np.ndarray

    def _place(self, p: dict[str, np.ndarray]) -> np.ndarray:
        return self.target + [0.0, 0.0, RELEASE_ABOVE_M]


class _LiftPlace(_Place, PickPlaceDemonstrator):
    pass


class _StackPlace(_Place, StackDemonstrator):
    """cubeA, with the Stack operator's grasp yaw that keeps the fingers off a nearby cubeB."""


class _CanPlace(_Place, CanDemonstrator):
    pass


_SKILLS: dict[str, type[PickPlaceDemonstrator]] = {
    "Lift": _LiftPlace,
    "Stack": _StackPlace,
    "PickPlaceCan": _CanPlace,
}
MAIN_OBJECT: dict[str, str] = {task: cls.OBJECT for task, cls in _SKILLS.items()}
"""task -> the object its reset skill moves (tasks without an entry have no pick skill)."""


def place_skill(task: str, target: np.ndarray, rng: np.random.Generator) -> PickPlaceDemonstrator:
    """A crisp (quality 1.0) operator that grasps the task's main object where the observation
    says it is and releases it with its centre over ``target`` (3,) m, closed loop."""
    if task not in _SKILLS:
        raise KeyError(f"no pick-and-place skill for task {task!r}")
    skill = _SKILLS[task](DemoConfig(quality=1.0))
    skill.target = np.asarray(target, dtype=np.float64)
    skill.reset(rng)
    return skill


@dataclass(frozen=True)
class Box:
    """Where one object's centre may lie right after a reset (world frame, metres)."""

    lo: np.ndarray
    """(2,) min xy."""
    hi: np.ndarray
    """(2,) max xy."""
    z: float
    """Reference height of the sampler (the table top)."""

    def contains(self, pos: np.ndarray, tol: float) -> bool:
        xy_ok = bool(np.all(pos[:2] >= self.lo - tol) and np.all(pos[:2] <= self.hi + tol))
        return xy_ok and self.z - 0.05 <= float(pos[2]) <= self.z + 0.15


def _samplers(env: Any) -> list[Any]:
    pi = getattr(env, "placement_initializer", None)
    if pi is None:
        return []
    return list(pi.samplers.values()) if hasattr(pi, "samplers") else [pi]


def active_objects(env: Any) -> list[str]:
    """Physical objects taking part in the episode (PickPlace's single-object mode parks the
    others far away)."""
    names = [o.name for o in env.model.mujoco_objects if not o.name.startswith("Visual")]
    if getattr(env, "single_object_mode", 0) and getattr(env, "obj_to_use", None):
        names = [n for n in names if n == env.obj_to_use]
    return names


def placement_bounds(env: Any, scale: float = 1.0) -> dict[str, Box]:
    """Per active object, the box its placement sampler draws from; ``scale`` widens the box
    about the sampler's reference point (the ``object_xy_scale`` variant)."""
    active = set(active_objects(env))
    out: dict[str, Box] = {}
    for s in _samplers(env):
        ref = np.asarray(s.reference_pos, dtype=np.float64)
        lo = ref[:2] + scale * np.array([s.x_range[0], s.y_range[0]], dtype=np.float64)
        hi = ref[:2] + scale * np.array([s.x_range[1], s.y_range[1]], dtype=np.float64)
        for obj in s.mujoco_objects:
            if obj.name in active:
                out[obj.name] = Box(np.minimum(lo, hi), np.maximum(lo, hi), float(ref[2]))
    return out


def placement_ranges(env: Any) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per active object: its sampler's reference point (3,) and the xy offsets (lo (2,), hi
    (2,)) of its placement box from that point."""
    active = set(active_objects(env))
    out = {}
    for s in _samplers(env):
        ref = np.asarray(s.reference_pos, dtype=np.float64)
        lo = np.array([s.x_range[0], s.y_range[0]], dtype=np.float64)
        hi = np.array([s.x_range[1], s.y_range[1]], dtype=np.float64)
        for obj in s.mujoco_objects:
            if obj.name in active:
                out[obj.name] = (ref, np.minimum(lo, hi), np.maximum(lo, hi))
    return out


def ring_offset(offset: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: float) -> np.ndarray:
    """An xy offset inside the box [lo, hi] (which holds 0) moved to the ring between that box
    and the box scaled by ``scale`` (> 1) about 0, so that uniform draws in the box become
    uniform draws over the ring's area, none inside the box: along its ray, the box "radius"
    r (the largest of |o_i| / half-width on its side, in [0, 1]) becomes
    sqrt(1 + (scale^2 - 1) r^2), in [1, scale]. The study's OOD starts come from the expanded
    boundary, not from rho_0 again."""
    if not scale > 1:
        raise ValueError(f"the OOD ring needs scale > 1, got {scale}")
    if not (np.all(lo < 0) and np.all(hi > 0)):
        raise ValueError(f"placement box offsets {lo}..{hi} do not contain the reference point")
    half = np.where(offset >= 0, hi, -lo)
    r = float(np.max(np.abs(offset) / half))
    if r < 1e-12:  # the reference point itself: onto the ring's inner edge along +x
        return np.array([hi[0], 0.0]) * (1.0 + 1e-9)
    r = min(r, 1.0)
    return offset * (np.sqrt(1.0 + (scale**2 - 1.0) * r**2) / r)


def sampler_reference(env: Any) -> dict[str, np.ndarray]:
    """Per object, the (3,) reference point of its placement sampler."""
    return {
        o.name: np.asarray(s.reference_pos, dtype=np.float64)
        for s in _samplers(env)
        for o in s.mujoco_objects
    }


def object_qpos_start(env: Any, name: str) -> int | None:
    """Index in ``qpos`` of the free joint of object ``name`` (None: the object has none)."""
    for obj in env.model.mujoco_objects:
        if obj.name == name and obj.joints:
            addr = env.sim.model.get_joint_qpos_addr(obj.joints[0])
            return int(addr[0] if isinstance(addr, tuple) else addr)
    return None


def pull_back(env: Any, name: str, to: np.ndarray) -> None:
    """Instrumentation: put object ``name`` at ``to`` (3,), upright and at rest."""
    start = object_qpos_start(env, name)
    if start is None:
        raise KeyError(f"object {name!r} has no free joint to pull back")
    qpos = env.sim.data.qpos
    qpos[start : start + 3] = to
    qpos[start + 3 : start + 7] = (1.0, 0.0, 0.0, 0.0)
    env.sim.data.qvel[:] = 0.0
    env.sim.forward()


def home_arm(env: Any) -> None:
    """Put the arm at its home joint pose, at rest (the object stays where it is). In a real cell
    this is a joint-space homing move; the Cartesian skills cannot undo a twisted wrist."""
    from actors.sim.initial_state import settle

    robot = env.robots[0]
    env.sim.data.qpos[robot._ref_joint_pos_indexes] = robot.init_qpos
    env.sim.data.qvel[robot._ref_joint_vel_indexes] = 0.0
    settle(env)


def load_trajectory(path: str | Path, action_dim: int) -> np.ndarray:
    """(T, action_dim) float64 delta actions from an ``.npy`` array or an episode ``.mcap`` (an
    episode recorded in the absolute action space is an error: a trajectory is played as
    deltas, converted by the cell, from wherever the arm is)."""
    p = Path(path)
    if p.suffix == ".npy":
        actions = np.load(p, allow_pickle=False)
    elif p.suffix == ".mcap":
        from episodes.format import read_episode
        from episodes.meta_record import episode_action_space

        episode = read_episode(p)
        if episode_action_space(episode.meta.extra) != "delta":
            raise ValueError(
                f"trajectory {p}: recorded in the absolute action space; a reset "
                "trajectory must hold delta actions"
            )
        actions = episode.steps.actions
    else:
        raise ValueError(f"trajectory {p}: expected a .npy action array or an episode .mcap")
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != action_dim or not len(actions):
        raise ValueError(
            f"trajectory {p}: actions of shape {actions.shape}, need (T>0, {action_dim})"
        )
    if not np.all(np.isfinite(actions)) or np.any(np.abs(actions) > 1.0):
        raise ValueError(f"trajectory {p}: actions must be finite and within [-1, 1]")
    return actions


def release_and_retract(action_dim: int, steps: int) -> np.ndarray:
    """The built-in trajectory: open the gripper and move up (e.g. let go of a lifted object)."""
    action = np.zeros(action_dim)
    action[2], action[-1] = 0.5, -1.0
    return np.tile(action, (steps, 1))
