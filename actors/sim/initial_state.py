"""Exact, serialisable initial states of robosuite episodes, and how to restore them.

``sim.set_state_from_flattened`` alone does not reproduce an episode (STACK.md). Four pieces of
state live outside robosuite's flat state ``[time, qpos, qvel]`` and are handled here:

1. model-level randomisation (Lift draws the cube size when it builds the model): the model XML is
   saved and, when it differs from the loaded one, reloaded with ``env.reset_from_xml_string``;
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

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
SCHEMA_VERSION = 1
"""Version of the ``to_dict`` layout; ``from_dict`` refuses any other."""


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
    """The MJCF string the sim was compiled from (before robosuite's XML processors)."""
    seed: int | None
    """Seed the reset was drawn with (None: drawn from the env's running rng stream)."""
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


def restore(env: Any, state: InitialState, loaded_xml: str) -> str:
    """Put ``env`` exactly into ``state``; returns the model XML now loaded.

    Reloads the model only when ``state.model_xml`` differs from ``loaded_xml`` (a hard reset,
    0.2-2 s); otherwise a deterministic soft reset (a few ms). Blocks for that long.
    """
    if state.model_xml != loaded_xml:
        env.reset_from_xml_string(state.model_xml)
    else:
        env.deterministic_reset = True
        try:
            env.reset()
        finally:
            env.deterministic_reset = False
    sim = env.sim
    expected = sim.get_state().flatten().shape
    if state.flat_state.shape != expected:
        raise ValueError(f"flat_state shape {state.flat_state.shape} != sim state {expected}")
    if state.integration_state is not None:
        mujoco.mj_setState(
            sim.model._model, sim.data._data, np.array(state.integration_state), _INTEGRATION
        )
    else:
        sim.set_state_from_flattened(np.array(state.flat_state))
    settle(env)
    return state.model_xml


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
