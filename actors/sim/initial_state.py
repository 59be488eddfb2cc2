"""Exact, serialisable initial states of robosuite episodes, and how to restore them.

``sim.set_state_from_flattened`` alone does not reproduce an episode (STACK.md). Four pieces of
state live outside robosuite's flat state ``[time, qpos, qvel]`` and are handled here:

1. model-level randomisation (Lift draws the cube size when it builds the model): the model XML is
   saved, but only as a *check*. An initial state is data, never code: a cell never hands a
   stored XML to MuJoCo's loader (it names local files that MuJoCo would open). The cell rebuilds
   its model from its own config and the state's seed (``RobosuiteCell.reset``) and compares
   :func:`model_digest` of the two; a stored model that differs is refused by name
   (:class:`ForeignModel`), and only the state vectors are applied (:func:`restore`);
2. the arm controllers' goal, reference joints and mass matrix: rebuilt from the set state by
   ``settle``, which ``RobosuiteCell`` also calls after every sampled reset (robosuite itself
   builds them from half-set joints and stale kinematics, which no saved state could reproduce);
3. observable sampling timers and the observation cache: every observable is reset;
4. MuJoCo's integration state beyond ``[time, qpos, qvel]`` (``qacc_warmstart``, ``ctrl``, ``act``,
   mocap poses, ...): captured with ``mujoco.mj_getState(mjSTATE_INTEGRATION)`` and restored with
   ``mj_setState``. Right after a reset these are all zero, so flat-state-only restores measured
   exact too; the field is kept so that nothing hidden depends on that.

Measured (Lift and NutAssemblySquare, scripted episodes of 68 and 178 steps): replay from a captured
initial state is bit-identical (max deviation 0.0) in the same env, in a fresh env and in a fresh
process. Only states captured right after a reset are supported: restoring a mid-episode snapshot
diverges (0.12 within 30 steps on Lift) because controller internals are not captured.

``InitialState.to_dict`` uses only str / int / None and float64 numpy arrays, so other modules can
msgpack-encode it (no pickle).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
SCHEMA_VERSION = 1
"""Version of the ``to_dict`` layout; ``from_dict`` refuses any other."""


_ASSET_PATH = re.compile(r'file="[^"]*?/robosuite/models/assets/')
"""A robosuite asset path up to the assets folder: it names the install, not the model."""


class ForeignModel(ValueError):
    """A stored initial state's model is not the one this cell builds itself; the message says
    what differed. The cell stays usable (in a fresh state of its own model)."""


def canonical_model_xml(xml: str) -> str:
    """``xml`` with robosuite's asset folder written ``file="robosuite://`` (installs differ)."""
    return _ASSET_PATH.sub('file="robosuite://', xml)


def model_digest(xml: str) -> str:
    """sha256 (hex) of :func:`canonical_model_xml`: equal for the same model on any install."""
    return hashlib.sha256(canonical_model_xml(xml).encode()).hexdigest()


def model_difference(stored: str, own: str, context: int = 60) -> str:
    """Where ``stored`` first differs from ``own`` (canonical forms), for an error message."""
    a, b = canonical_model_xml(stored), canonical_model_xml(own)
    if a == b:
        return "no difference"
    la, lb = a.splitlines(), b.splitlines()
    for n, (x, y) in enumerate(zip(la, lb), start=1):
        if x != y:
            col = next(i for i, (p, q) in enumerate(zip(x + "\0", y + "\0")) if p != q)
            lo = max(0, col - context // 3)
            return (
                f"line {n} col {col + 1}: stored {x[lo : lo + context]!r}, "
                f"this cell's {y[lo : lo + context]!r}"
            )
    extra = len(la) - len(lb)
    more, rest = ("stored", la[len(lb)]) if extra > 0 else ("this cell's", lb[len(la)])
    return f"{more} model has {abs(extra)} more line(s), first {rest[:context]!r}"


def _frozen_f64(array: Any) -> np.ndarray:
    out = np.array(array, dtype=np.float64, copy=True).reshape(-1)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class InitialState:
    """Everything needed to put a robosuite env back into the state right after a reset."""

    task: str
    """robosuite env name the state belongs to, e.g. ``"Lift"``; checked on restore."""
    flat_state: np.ndarray
    """(1 + nq + nv,) float64: ``sim.get_state().flatten()`` = [time, qpos, qvel]."""
    model_xml: str
    """The MJCF string the sim was compiled from (before robosuite's XML processors). A check
    only: a cell compares it (``model_digest``) with the model it builds itself, never loads it."""
    seed: int | None
    """Seed the reset was drawn with (None: drawn from the env's running rng stream); a cell
    whose loaded model is not the state's rebuilds its own model for this seed."""
    integration_state: np.ndarray | None = None
    """(mj_stateSize(mjSTATE_INTEGRATION),) float64 from ``mj_getState``; includes
    ``qacc_warmstart``, ``ctrl`` and ``act``. None: only ``flat_state`` is restored."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "flat_state", _frozen_f64(self.flat_state))
        if self.integration_state is not None:
            object.__setattr__(self, "integration_state", _frozen_f64(self.integration_state))

    def to_dict(self) -> dict[str, Any]:
        """Plain types and float64 arrays only; inverse of ``from_dict``."""
        return {
            "schema_version": SCHEMA_VERSION,
            "task": self.task,
            "flat_state": np.array(self.flat_state),
            "model_xml": self.model_xml,
            "seed": self.seed,
            "integration_state": (
                None if self.integration_state is None else np.array(self.integration_state)
            ),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> InitialState:
        """Rebuild from ``to_dict`` output; raises ValueError on an unknown schema version."""
        version = d.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(f"InitialState schema_version {version!r}, expected {SCHEMA_VERSION}")
        integ = d.get("integration_state")
        seed = d.get("seed")
        return cls(
            task=str(d["task"]),
            flat_state=np.asarray(d["flat_state"], dtype=np.float64),
            model_xml=str(d["model_xml"]),
            seed=None if seed is None else int(seed),
            integration_state=None if integ is None else np.asarray(integ, dtype=np.float64),
        )


def capture(env: Any, task: str, model_xml: str, seed: int | None) -> InitialState:
    """Snapshot ``env`` (a robosuite env, right after ``reset``) as an InitialState."""
    model, data = env.sim.model._model, env.sim.data._data
    integ = np.empty(mujoco.mj_stateSize(model, _INTEGRATION), dtype=np.float64)
    mujoco.mj_getState(model, data, integ, _INTEGRATION)
    return InitialState(
        task=task,
        flat_state=env.sim.get_state().flatten(),
        model_xml=model_xml,
        seed=seed,
        integration_state=integ,
    )


def restore(env: Any, state: InitialState) -> None:
    """Put ``env`` exactly into ``state``'s vectors; blocks a few ms (a deterministic soft reset).

    The env's loaded model must already be the state's (``RobosuiteCell.reset`` checks that with
    :func:`model_digest`); ``state.model_xml`` is never read here. Applies the integration state
    (time, qpos, qvel, act, warm-start, ctrl, applied forces, mocap, ...) when the state has one,
    else the flat state ``[time, qpos, qvel]``. ValueError when a vector's size does not fit the
    model or the integration state's ``[time, qpos, qvel]`` is not ``flat_state``.
    """
    sim = env.sim
    model = sim.model._model
    env.deterministic_reset = True
    try:
        env.reset()
    finally:
        env.deterministic_reset = False
    expected = sim.get_state().flatten().shape
    if state.flat_state.shape != expected:
        raise ValueError(f"flat_state shape {state.flat_state.shape} != sim state {expected}")
    if state.integration_state is not None:
        size = mujoco.mj_stateSize(model, _INTEGRATION)
        if state.integration_state.shape != (size,):
            raise ValueError(
                f"integration_state shape {state.integration_state.shape} != ({size},) "
                "of this model"
            )
        if not np.array_equal(state.integration_state[: expected[0]], state.flat_state):
            raise ValueError("integration_state does not start with flat_state [time, qpos, qvel]")
        mujoco.mj_setState(model, sim.data._data, np.array(state.integration_state), _INTEGRATION)
    else:
        sim.set_state_from_flattened(np.array(state.flat_state))
    settle(env)


def settle(env: Any) -> None:
    """Make everything outside the MuJoCo state a function of the MuJoCo state alone.

    robosuite builds its controllers in the middle of a reset, from half-set joints and stale
    kinematics (e.g. the OSC mass matrix, the gripper's reference joints), so a restored state
    would start with different controller internals. Calling this after every reset, sampled or
    restored, makes both start identically: forward kinematics, controllers rebuilt from the
    current pose, observables reset.
    """
    env.sim.forward()
    _reset_controllers(env)
    _reset_observables(env)


def _reset_controllers(env: Any) -> None:
    """Rebuild every robot's controllers from the current sim state (goal = current pose)."""
    for robot in env.robots:
        robot._load_controller()
        robot.composite_controller.update_state()
        robot.composite_controller.reset()
        for arm in robot.arms:
            if robot.has_gripper[arm]:
                robot.gripper[arm].current_action = np.zeros(robot.gripper[arm].dof)


def _reset_observables(env: Any) -> None:
    """Reset sampling timers and caches of all observables, then refresh them from the sim."""
    env._obs_cache = {}
    for observable in env._observables.values():
        observable.reset()
    env.update_state()
    env._get_observations(force_update=True)
