"""Running reset plans on a simulated cell: primitive -> exact restore -> verification.

Primitives (``ResetPlan.primitive``), as implemented in simulation. Every plan names its target
state: an exact ``plan.target``, or a draw of the env's distribution with ``params["seed"]``
(optionally the ``object_xy_scale`` variant rho'_0: every object's offset from its placement
sampler's reference point scaled by ``params["scale"]``, i.e. expanded placement ranges).

* ``restore_state``: restore the target exactly (or draw it), nothing physical.
* ``pick_and_place`` (after a failure: put the object at the planned pose): the target state is
  computed first (a second, camera-less copy of the env, the *planner*, draws or restores it and
  reads where the task's main object rests there); then the cell's arm lets go, lifts clear and
  goes home (sim: its joints are set to the home pose, a real cell's joint-space homing move),
  grasps the object where
  the cell's observation says it is and puts it down at that position (``place_skill``, closed
  loop; a crisp scripted operator). The primitive fails when the object is out of reach, when the
  skill does not finish in ``skill_steps`` steps, or lands the object more than
  ``place_tolerance_m`` from the planned xy (``details["place_error_m"]`` says how far). The
  object's yaw, the arm's joints and any other object are then set by the exact restore.
* ``retrieve``: like ``pick_and_place``, but an object outside the workspace is first pulled back
  to its sampler's reference point by instrumentation (``details["retrieved"] = "1"``).
* ``replay_trajectory`` (after a success, e.g. take the object off the hook): the recorded
  trajectory of the task (``trajectories[task]``: ``.npy`` actions or an episode ``.mcap``) is
  replayed open loop from wherever the episode left the cell; the built-in default opens the
  gripper and retracts upwards for ``motion_steps`` steps. Then the exact restore.
* ``operator``: a person has reset the cell; in simulation the exact restore, never failed by
  injection.

Tasks without a pick skill (``actors.sim.reset_skills.MAIN_OBJECT``; e.g. the square nut) run the
built-in retract instead of the pick and say so (``details["skill"] = "none"``).

Verification before answering: the cell is at step 0 of a fresh reset; its state equals the
target bit-exactly (``plan.target``, or after a pick-and-place of a seeded draw the planner's
draw); a seeded draw carries its seed; every active object's centre lies in its
placement sampler's box (scaled for the variant; 1 cm slack for settling) and the arm's joints
are within 0.15 rad of the robot's home pose. Explicit targets are checked for exactness only
(they may come from anywhere, e.g. a failed rollout of a variant).

A *near* target (``params["near_radius"]``, with a fresh ``params["seed"]``: the reset service's
``explicit_near_radius_m``) is not restored but drawn around: a fresh rho_0 draw of that seed (the
robot's start as rho_0 draws it, and the episode's sampling noise from the new seed) with every
active object moved to its pose in the stored state plus a uniform xy offset within the radius
(drawn from the seed), re-settled (:func:`near_state`). Verified: the seed, each object within
the radius (+ 1 cm settling slack) of its stored position, the arm at home. So a rollout of the
same checkpoint from it is a new attempt near the failure, not a replay of it (a restored state
carries the failure's own seed, which reseeds the policy's noise: the same rollout, bit for bit).

An explicit target is data, never code (``RobosuiteCell.reset``): the cell rebuilds its own model
and applies the target's state vectors only; a target whose model is not the one the cell builds
itself (another task's, altered, naming local files) is refused by name (``ok=False``, reason
``refused target T of plan P: ...``) and the cell goes on with the next plan.

Failure injection: ``fail_probs[primitive]`` is the probability that the primitive reports
``ok=False`` (reason ``injected failure``), drawn from the executor's own seeded generator before
anything moves. Everything blocks the actor's loop between episodes: ms for a soft restore, up to
~1.5 s with a pick-and-place and a model rebuild. ``timeout_s`` is checked between skill steps and
after the restore; MuJoCo's reset itself cannot be interrupted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from actors.sim import reset_skills as skills
from actors.sim.initial_state import ForeignModel, model_digest
from actors.sim.robosuite_cell import RobosuiteCell
from actors.sim.starts import near_state, scale_objects
from actors.sim.wire import from_wire, to_wire
from bus import messages as m

PRIMITIVES = ("restore_state", "replay_trajectory", "pick_and_place", "retrieve", "operator")
_PICK = ("pick_and_place", "retrieve")
HOME_TOLERANCE_RAD = 0.15
"""Max |joint - home| of the arm in a valid initial state (robosuite's noise: 0.02 rad std)."""
BOX_SLACK_M = 0.01
"""Slack of the placement-box check (objects settle by a few mm after placement)."""


class PrimitiveFailed(Exception):
    """The primitive could not do its job; the message says why."""


@dataclass(frozen=True)
class ResetExecConfig:
    fail_probs: Mapping[str, float] = field(default_factory=dict)
    """Injected failure probability per primitive name (``operator`` is never failed)."""
    motion_steps: int = 10
    """Env steps of the built-in release-and-retract trajectory."""
    trajectories: Mapping[str, str] = field(default_factory=dict)
    """task -> recorded trajectory file replayed by ``replay_trajectory`` (.npy or .mcap)."""
    skill_steps: int = 300
    """Step budget of one pick-and-place (15 s at 20 Hz)."""
    place_tolerance_m: float = 0.02
    """Max xy distance of the placed object from the planned position."""
    reach_m: float = 0.3
    """An object farther than this (xy) from its sampler's reference point, or off its table, is
    out of reach: ``pick_and_place`` fails, ``retrieve`` pulls it back first."""
    seed: int = 0
    """Seeds the failure-injection generator and the skill's motion noise."""


@dataclass(frozen=True)
class ResetOutcome:
    result: m.ResetResult
    state: m.InitialState | None
    """The verified initial state the next episode starts from (None when the reset failed)."""


class ResetExecutor:
    """Runs plans on one cell. Not thread-safe: call from the actor's loop only."""

    def __init__(self, cell: RobosuiteCell, cell_id: str, config: ResetExecConfig):
        self.cell, self.cell_id, self.config = cell, cell_id, config
        self._rng = np.random.default_rng(config.seed)  # injection only: plans fail reproducibly
        self._skill_rng = np.random.default_rng([config.seed, 1])
        self._planner: RobosuiteCell | None = None
        unknown = set(config.fail_probs) - set(PRIMITIVES)
        if unknown:
            raise ValueError(f"fail_probs for unknown primitives {sorted(unknown)}")
        self._trajectory = None
        self._near: dict[str, np.ndarray] = {}
        """Object -> the stored xy the last near plan drew around (what verify checks)."""
        if (path := config.trajectories.get(cell.config.task)) is not None:
            self._trajectory = skills.load_trajectory(path, cell.action_dim)  # fail at start

    def close(self) -> None:
        if self._planner is not None:
            self._planner.close()
            self._planner = None

    def run(self, plan: m.ResetPlan) -> ResetOutcome:
        """Run ``plan`` (blocks, see module docstring); never raises for a bad plan.

        ``ok``: the primitive ran (no injected failure, error or timeout); ``verified``: the
        verification passed too, and only then is ``state`` set.
        """
        t0 = time.monotonic()
        details: dict[str, str] = {}
        ok, reason, state, expected = True, "", None, None
        try:
            expected = self._primitive(plan, t0 + plan.timeout_s, details)
            state = to_wire(self.cell.capture_initial_state())
        except PrimitiveFailed as exc:
            ok, reason = False, str(exc)
        except ForeignModel as exc:  # a stored state is data: a model not the cell's is refused
            ok, reason = False, f"refused target {plan.target_id} of plan {plan.plan_id}: {exc}"
            # the service drops it (a near plan: the stored state it was drawn around): never fits
            details["refused_target"] = plan.params.get("near_of", plan.target_id)
        except (ValueError, KeyError, RuntimeError, LookupError) as exc:
            ok, reason = False, f"{type(exc).__name__}: {exc}"
        duration = time.monotonic() - t0
        if ok and duration > plan.timeout_s:
            ok, reason, state = (
                False,
                f"took {duration:.2f} s > timeout {plan.timeout_s:.2f} s",
                None,
            )
        if state is not None and (problem := self.verify(plan, state, expected)):
            reason, state = f"verification failed: {problem}", None
        result = m.ResetResult(
            plan_id=plan.plan_id,
            cell=self.cell_id,
            ok=ok,
            verified=state is not None,
            duration_s=duration,
            reason=reason,
            t_unix_ns=time.time_ns(),
            details=details,
        )
        return ResetOutcome(result, state)

    # -- primitives ---------------------------------------------------------------------------
    def _primitive(
        self, plan: m.ResetPlan, deadline: float, details: dict[str, str]
    ) -> m.InitialState | None:
        """Run the primitive; the exact state the cell must now be in (None: only checks)."""
        if plan.primitive not in PRIMITIVES:
            raise PrimitiveFailed(f"unknown primitive {plan.primitive!r}")
        p = self.config.fail_probs.get(plan.primitive, 0.0)
        if plan.primitive != "operator" and p > 0 and self._rng.random() < p:
            raise PrimitiveFailed(f"injected failure (p={p:g}) in {plan.primitive}")
        if plan.primitive in ("restore_state", "operator"):
            details["skill"] = "restore"
            self._reach(self.cell, plan)
            return None
        if plan.primitive in _PICK and self.cell.config.task in skills.MAIN_OBJECT:
            target = self._reach(self.planner, plan)  # the state to reach, computed off-cell
            self._pick_and_place(plan.primitive == "retrieve", deadline, details)
            self.cell.reset(from_wire(target))
            return target
        traj = self._trajectory if plan.primitive == "replay_trajectory" else None
        details["skill"] = (
            "trajectory"
            if traj is not None
            else ("retract" if plan.primitive == "replay_trajectory" else "none")
        )
        if traj is None:
            traj = skills.release_and_retract(self.cell.action_dim, self.config.motion_steps)
        self._play(traj, deadline)
        self._reach(self.cell, plan)  # no object to place: the exact restore / draw on the cell
        return None

    def _reach(self, cell: RobosuiteCell, plan: m.ResetPlan) -> m.InitialState:
        """Put ``cell`` into the plan's target (restore, near draw, or seeded draw + variant);
        its state."""
        if plan.target is not None and "near_radius" in plan.params:
            self._near = near_state(
                cell,
                from_wire(plan.target),
                int(plan.params["seed"]),
                float(plan.params["near_radius"]),
            )
        elif plan.target is not None:
            cell.reset(from_wire(plan.target))
        else:
            cell.reset(seed=int(plan.params["seed"]))
            if plan.params.get("variant") == "object_xy_scale":
                scale_objects(cell, float(plan.params.get("scale", "1")))
        return to_wire(cell.capture_initial_state())

    @property
    def planner(self) -> RobosuiteCell:
        """A camera-less copy of the cell's env that computes target states (built on first use,
        ~0.3-2 s)."""
        if self._planner is None:
            self._planner = RobosuiteCell(replace(self.cell.config, cameras=()))
        return self._planner

    def _pick_and_place(self, retrieve: bool, deadline: float, details: dict[str, str]) -> None:
        """Grasp the main object where the cell sees it, put it where the planner holds it."""
        task = self.cell.config.task
        name = skills.MAIN_OBJECT[task]
        goal = self.planner.privileged()[f"{name}_pos"]  # planner holds the target state
        env = self.cell.env
        pos = self.cell.privileged().get(f"{name}_pos")  # where the cell sees the object
        if pos is None:
            raise PrimitiveFailed(f"{name} not found in the cell's observation")
        details.update(
            skill="pick_and_place", object=name, target_xy=",".join(f"{v:.4f}" for v in goal[:2])
        )
        ref = skills.sampler_reference(env).get(name, goal)
        if not self._in_reach(name, pos, ref):
            if not retrieve:
                raise PrimitiveFailed(
                    f"{name} at {np.round(pos, 3).tolist()} is out of reach (retrieve it first)"
                )
            skills.pull_back(env, name, np.array([ref[0], ref[1], goal[2] + 0.01]))
            self._play(np.zeros((5, self.cell.action_dim)), deadline)  # let it settle
            details["retrieved"] = "1"
        # let go and lift clear of the object, then home the arm (a learned policy may leave
        # the wrist where the Cartesian skill cannot recover it)
        self._play(
            skills.release_and_retract(self.cell.action_dim, self.config.motion_steps), deadline
        )
        skills.home_arm(env)
        skill = skills.place_skill(task, goal, self._skill_rng)
        steps = 0
        while not skill.done:
            if steps >= self.config.skill_steps:
                raise PrimitiveFailed(
                    f"pick-and-place did not finish in {steps} steps (phase {skill.phase})"
                )
            if time.monotonic() > deadline:
                raise PrimitiveFailed(f"pick-and-place ran past the plan timeout ({steps} steps)")
            env.step(self.cell.from_delta(skill.act(self.cell.privileged(), {})))
            steps += 1
        placed = self.cell.privileged()[f"{name}_pos"]
        error = float(np.linalg.norm(placed[:2] - goal[:2]))
        details.update(steps=str(steps), place_error_m=f"{error:.4f}")
        if error > self.config.place_tolerance_m:
            raise PrimitiveFailed(
                f"placed {name} {error:.3f} m from the target "
                f"(tolerance {self.config.place_tolerance_m:g} m)"
            )

    def _in_reach(self, name: str, pos: np.ndarray, ref: np.ndarray) -> bool:
        near = float(np.linalg.norm(pos[:2] - ref[:2])) <= self.config.reach_m
        return near and ref[2] - 0.05 <= float(pos[2]) <= ref[2] + 0.4

    def _play(self, actions: np.ndarray, deadline: float) -> None:
        for action in actions:
            if time.monotonic() > deadline:
                raise PrimitiveFailed("motion ran past the plan timeout")
            self.cell.env.step(self.cell.from_delta(action))  # skills and trajectories: deltas

    # -- verification -------------------------------------------------------------------------
    def verify(
        self, plan: m.ResetPlan, state: m.InitialState, expected: m.InitialState | None = None
    ) -> str:
        """Empty when the cell is in a valid initial state for ``plan``; else what is wrong."""
        if self.cell.steps != 0:
            return f"cell at step {self.cell.steps}, not at a fresh reset"
        if plan.target is not None and "near_radius" in plan.params:
            return self._verify_near(plan, state)
        exact = plan.target if plan.target is not None else expected
        if exact is not None:
            if model_digest(exact.model_xml) != model_digest(state.model_xml) or not np.array_equal(
                exact.flat_state, state.flat_state
            ):
                diff = (
                    float(np.max(np.abs(exact.flat_state - state.flat_state)))
                    if (exact.flat_state.shape == state.flat_state.shape)
                    else float("inf")
                )
                return f"state differs from target {plan.target_id} (max |d| {diff:.3g})"
        if plan.target is not None:
            return ""  # explicit states: exactness only
        if "seed" in plan.params and state.seed != int(plan.params["seed"]):
            return f"drawn with seed {state.seed}, plan names {plan.params['seed']}"
        scale = (
            float(plan.params.get("scale", "1"))
            if (plan.params.get("variant") == "object_xy_scale")
            else 1.0
        )
        return self.in_distribution(scale)

    def _verify_near(self, plan: m.ResetPlan, state: m.InitialState) -> str:
        """A near draw: its own seed, each object within the radius of its stored position (+
        settling slack), the arm at home."""
        if state.seed != int(plan.params["seed"]):
            return f"drawn with seed {state.seed}, plan names {plan.params['seed']}"
        radius = float(plan.params["near_radius"]) + BOX_SLACK_M
        priv = self.cell.privileged()
        for name, xy in self._near.items():
            pos = priv.get(f"{name}_pos")
            if pos is not None and float(np.linalg.norm(pos[:2] - xy)) > radius:
                return f"{name} {np.linalg.norm(pos[:2] - xy):.3f} m from its stored position"
        return self._arm_home()

    def _arm_home(self) -> str:
        robot = self.cell.env.robots[0]
        joints = self.cell.env.sim.data.qpos[robot._ref_joint_pos_indexes]
        far = float(np.max(np.abs(joints - robot.init_qpos)))
        return f"arm {far:.3f} rad from its home pose" if far > HOME_TOLERANCE_RAD else ""

    def in_distribution(self, scale: float = 1.0) -> str:
        """Empty when every active object lies in its placement box (with ``scale`` > 1: in the
        ring between that box and the box x ``scale``) and the arm is at home; else what is
        wrong."""
        env = self.cell.env
        priv = self.cell.privileged()
        inner = skills.placement_bounds(env) if scale > 1 else {}
        for name, box in skills.placement_bounds(env, scale).items():
            pos = priv.get(f"{name}_pos")
            if pos is not None and not box.contains(pos, BOX_SLACK_M):
                return (
                    f"{name} at {np.round(pos, 3).tolist()} outside its initial-state range "
                    f"x {np.round([box.lo[0], box.hi[0]], 3).tolist()} "
                    f"y {np.round([box.lo[1], box.hi[1]], 3).tolist()}"
                )
            if pos is not None and name in inner and inner[name].contains(pos, -BOX_SLACK_M):
                return f"{name} at {np.round(pos, 3).tolist()} inside rho_0's box (not rho'_0)"
        return self._arm_home()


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
