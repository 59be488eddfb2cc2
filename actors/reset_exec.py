"""Running reset plans on a simulated cell: primitive -> verification -> ``ResetResult``.

Primitives (``ResetPlan.primitive``), as implemented in simulation:

* ``restore_state``: restore ``plan.target`` exactly, or draw from the env's distribution with
  ``params["seed"]`` (optionally the ``object_xy_scale`` variant: the object's offset from the
  table centre scaled by ``params["scale"]``, i.e. an expanded placement range, rho'_0);
* ``replay_trajectory`` (after a success: "remove the object from the goal"), ``pick_and_place``
  and ``retrieve`` (after a failure: randomise the object's placement): a short scripted arm motion
  (open the gripper, retract upwards; ``motion_steps`` env steps) from wherever the last episode
  left the arm, then the same restore/draw as ``restore_state``. The motion stands in for the real
  skill; the reached state is the restore's, not the motion's. A real cell runs the real skill;
* ``operator``: a person has reset the cell; in simulation the exact restore/draw, never failed by
  injection.

Verification before answering: the cell is at step 0 of a fresh reset; every physical object lies
on the table (inside its extents, its height within ``[top - 0.01, top + 0.15]`` m); an exact target
was reached bit-exactly (flat state and model equal); a seeded draw carries its seed. Failure
injection: ``fail_probs[primitive]`` is the probability that the primitive reports ``ok=False``
(reason ``injected failure``), drawn from the executor's own seeded generator.

Everything blocks the caller (the actor's loop between episodes) for the reset: ms for a soft
restore, up to ~2 s for a model rebuild. ``timeout_s`` is checked between motion steps and after
the restore; MuJoCo's reset itself cannot be interrupted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from actors.sim.robosuite_cell import RobosuiteCell
from actors.sim.wire import from_wire, to_wire
from bus import messages as m

PRIMITIVES = ("restore_state", "replay_trajectory", "pick_and_place", "retrieve", "operator")
_MOTION = ("replay_trajectory", "pick_and_place", "retrieve")


@dataclass(frozen=True)
class ResetExecConfig:
    fail_probs: Mapping[str, float] = field(default_factory=dict)
    """Injected failure probability per primitive name (``operator`` is never failed)."""
    motion_steps: int = 10
    """Env steps of the scripted retract motion of the motion primitives."""
    seed: int = 0
    """Seeds the failure-injection generator."""


@dataclass(frozen=True)
class ResetOutcome:
    result: m.ResetResult
    state: m.InitialState | None
    """The verified initial state the next episode starts from (None when the reset failed)."""


class ResetExecutor:
    """Runs plans on one cell. Not thread-safe: call from the actor's loop only."""

    def __init__(self, cell: RobosuiteCell, cell_id: str, config: ResetExecConfig):
        self.cell, self.cell_id, self.config = cell, cell_id, config
        self._rng = np.random.default_rng(config.seed)
        unknown = set(config.fail_probs) - set(PRIMITIVES)
        if unknown:
            raise ValueError(f"fail_probs for unknown primitives {sorted(unknown)}")

    def run(self, plan: m.ResetPlan) -> ResetOutcome:
        """Run ``plan`` (blocks, see module docstring); never raises for a bad plan.

        ``ok``: the primitive ran (no injected failure, error or timeout); ``verified``: the
        verification passed too, and only then is ``state`` set.
        """
        t0 = time.monotonic()
        try:
            ok, reason = self._primitive(plan, t0)
            state = to_wire(self.cell.capture_initial_state()) if ok else None
        except (ValueError, KeyError, RuntimeError) as exc:
            ok, reason, state = False, f"{type(exc).__name__}: {exc}", None
        duration = time.monotonic() - t0
        if ok and duration > plan.timeout_s:
            ok, reason, state = False, f"took {duration:.2f} s > timeout {plan.timeout_s:.2f} s", None
        if state is not None and (problem := self.verify(plan, state)):
            reason, state = f"verification failed: {problem}", None
        result = m.ResetResult(plan_id=plan.plan_id, cell=self.cell_id, ok=ok,
                               verified=state is not None, duration_s=duration, reason=reason,
                               t_unix_ns=time.time_ns())  # fmt: skip
        return ResetOutcome(result, state)

    def _primitive(self, plan: m.ResetPlan, t0: float) -> tuple[bool, str]:
        if plan.primitive not in PRIMITIVES:
            return False, f"unknown primitive {plan.primitive!r}"
        p = self.config.fail_probs.get(plan.primitive, 0.0)
        if plan.primitive != "operator" and p > 0 and self._rng.random() < p:
            return False, f"injected failure (p={p:g}) in {plan.primitive}"
        if plan.primitive in _MOTION and not self._retract(t0 + plan.timeout_s):
            return False, "scripted motion ran past the plan timeout"
        if plan.target is not None:
            self.cell.reset(from_wire(plan.target))
        else:
            self.cell.reset(seed=int(plan.params["seed"]))
            if plan.params.get("variant") == "object_xy_scale":
                self._scale_objects(float(plan.params.get("scale", "1")))
        return True, ""

    def verify(self, plan: m.ResetPlan, state: m.InitialState) -> str:
        """Empty when the cell is in a valid initial state for ``plan``; else what is wrong."""
        if self.cell.steps != 0:
            return f"cell at step {self.cell.steps}, not at a fresh reset"
        if plan.target is not None:
            t = plan.target
            if t.model_xml != state.model_xml or not np.array_equal(t.flat_state, state.flat_state):
                diff = float(np.max(np.abs(t.flat_state - state.flat_state))) if (
                    t.flat_state.shape == state.flat_state.shape) else float("inf")  # fmt: skip
                return f"state differs from target {plan.target_id} (max |d| {diff:.3g})"
        elif "seed" in plan.params and state.seed != int(plan.params["seed"]):
            return f"drawn with seed {state.seed}, plan names {plan.params['seed']}"
        return self._objects_on_table()

    def _objects_on_table(self) -> str:
        env = self.cell.env
        if not hasattr(env, "table_offset") or not hasattr(env, "table_full_size"):
            return ""  # tasks without one table: only the exactness checks apply
        centre = np.asarray(env.table_offset, dtype=np.float64)
        half = np.asarray(env.table_full_size, dtype=np.float64)[:2] / 2
        priv = self.cell.privileged()
        for obj in env.model.mujoco_objects:
            pos = priv.get(f"{obj.name}_pos")
            if pos is None:
                continue
            if np.any(np.abs(pos[:2] - centre[:2]) > half) or not (
                    centre[2] - 0.01 <= pos[2] <= centre[2] + 0.15):  # fmt: skip
                return f"{obj.name} at {np.round(pos, 3).tolist()} is not on the table"
        return ""

    def _retract(self, deadline_s: float) -> bool:
        """Open the gripper and move up for ``motion_steps`` env steps; False past the deadline."""
        env = self.cell.env
        action = np.zeros(self.cell.action_dim)
        action[2], action[-1] = 0.5, -1.0
        for _ in range(self.config.motion_steps):
            if time.monotonic() > deadline_s:
                return False
            env.step(action)
        return True

    def _scale_objects(self, scale: float) -> None:
        """rho'_0: move each object's xy offset from the table centre by ``scale``; re-settle."""
        from actors.sim.initial_state import settle

        env = self.cell.env
        centre = np.asarray(getattr(env, "table_offset", np.zeros(3)), dtype=np.float64)
        for obj in env.model.mujoco_objects:
            if not obj.joints:
                continue
            addr = env.sim.model.get_joint_qpos_addr(obj.joints[0])
            start = addr[0] if isinstance(addr, tuple) else addr
            qpos = env.sim.data.qpos
            qpos[start:start + 2] = centre[:2] + scale * (qpos[start:start + 2] - centre[:2])
        settle(env)
        self.cell.reset(self.cell.capture_initial_state())  # public path: refreshes observations


class PlanInbox:
    """The newest reset plan for one cell, handed from Zenoh's thread to the actor's loop.

    A newer plan replaces an unread older one (the service only sends a new plan once the old
    one failed or timed out, so the older one is stale).
    """

    def __init__(self, bus: Any, cell: str):
        self._cond = threading.Condition()
        self._plan: m.ResetPlan | None = None
        bus.subscribe(bus.keys.reset_plan(cell), m.ResetPlan, self._on_plan)

    def _on_plan(self, _key: str, plan: m.ResetPlan) -> None:
        with self._cond:
            self._plan = plan
            self._cond.notify_all()

    def wait(self, stop: threading.Event, idle: Any, every_s: float = 1.0) -> m.ResetPlan | None:
        """Block until a plan arrives (None once ``stop`` is set); ``idle()`` every ``every_s``."""
        while not stop.is_set():
            idle()
            with self._cond:
                if self._plan is None:
                    self._cond.wait(every_s)
                plan, self._plan = self._plan, None
            if plan is not None:
                return plan
        return None
