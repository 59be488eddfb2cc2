"""A robosuite environment as an autoil ``Cell``.

Observation keys (``get_obs``) follow robosuite's names:

* robot keys as robosuite makes them (``robot0_eef_pos``, ``robot0_eef_quat`` (x,y,z,w),
  ``robot0_gripper_qpos``, ``robot0_joint_pos`` ...), float32;
* ``object``: robosuite's ``object-state`` vector (robomimic's name), float32. The per-object keys
  it concatenates (``cube_pos`` ...) and the ``robot0_proprio-state`` concatenation are dropped as
  redundant;
* ``<camera>_image``: (H,W,3) uint8, upright (robosuite renders bottom row first; we flip).

All low-dim observations are float32; ``sim_state`` and ``privileged`` are float64. Actions are
robosuite's (Da,); for Panda + OSC_POSE, Da = 7, in the robot base frame: with the default
``delta`` action space delta position (x 0.05 m per step), delta axis-angle (x 0.5 rad per
step), gripper (-1 open, +1 close), all in [-1, 1]; with ``absolute`` the target position (m)
and axis-angle orientation (rad), then the gripper (``actors.sim.action_space``).
"""

from __future__ import annotations

import gc
from dataclasses import dataclass
from typing import Any

import numpy as np

from actors.sim import initial_state as _initial_state
from actors.sim.action_space import configure, delta_to_absolute
from actors.sim.initial_state import InitialState
from actors.sim.privileged import privileged
from actors.sim.quiet import import_robosuite
from actors.sim.render import (
    RenderContextKeeper,
    apply_cheap_render,
    cheap_render_xml,
    release_render_context,
    upright,
)
from bus.messages.policy import check_action_space

_HORIZONS = {"Lift": 200, "NutAssemblySquare": 400, "PickPlaceCan": 400, "Stack": 300}


def check_task(task: str) -> str:
    """``task`` if robosuite registers an environment of that name; ConfigError naming the
    closest ones otherwise (before a command creates its output folder or spool)."""
    import difflib

    from bus.errors import ConfigError

    known = sorted(import_robosuite().environments.base.REGISTERED_ENVS)
    if task not in known:
        close = difflib.get_close_matches(task, known, n=3)
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        raise ConfigError(f"unknown robosuite task {task!r}: {hint}(known: {', '.join(known)})")
    return task


def default_horizon(task: str) -> int:
    """Max steps per episode at 20 Hz for ``task`` (about 3x a scripted expert's episode)."""
    return _HORIZONS.get(task, 400)


REFERENCE_HORIZONS = {"Lift": 400, "PickPlaceCan": 400, "NutAssemblySquare": 400, "Stack": 400}
"""Evaluation horizons (steps at 20 Hz) of the reference protocol. Lift, Can, Square: Diffusion
Policy's ``env_runner.max_steps`` for robomimic's proficient-human (ph) datasets
(``diffusion_policy/config/task/{lift,can,square}_lowdim.yaml``: 400 for ph, 500 for mh), equal
to robomimic's default ``experiment.rollout.horizon`` (400, ``robomimic/config/base_config.py``).
Stack has no robomimic dataset: robomimic's default rollout horizon, 400."""


def reference_horizon(task: str) -> int:
    """The reference protocol's evaluation horizon of ``task``; ValueError for a task it does not
    define (name the horizon explicitly then)."""
    if task not in REFERENCE_HORIZONS:
        raise ValueError(
            f"no reference evaluation horizon for task {task!r} (known: "
            f"{', '.join(sorted(REFERENCE_HORIZONS))}); give one explicitly"
        )
    return REFERENCE_HORIZONS[task]


@dataclass(frozen=True)
class SimCellConfig:
    """How to build one robosuite cell."""

    task: str = "Lift"
    """Any robosuite env name: Lift, NutAssemblySquare, PickPlaceCan, Stack ..."""
    robot: str = "Panda"
    """robosuite robot name."""
    controller: str = "OSC_POSE"
    """Arm part controller (OSC_POSE: pose targets)."""
    action_space: str = "delta"
    """``delta`` or ``absolute`` pose targets (OSC_POSE only): ``actors.sim.action_space``."""
    control_hz: float = 20.0
    """Policy steps per second (one env.step each)."""
    horizon: int | None = None
    """Max steps per episode; None: ``default_horizon(task)``. ``exec_actions`` raises past it."""
    cameras: tuple[str, ...] = ()
    """Camera names, e.g. ("agentview", "robot0_eye_in_hand"); empty: low-dim only, no renderer."""
    camera_hw: tuple[int, int] = (84, 84)
    """(height, width) of every camera image in pixels."""
    cheap_render: bool = True
    """Shadows, multisampling and reflections off (~4x faster rendering, STACK.md)."""
    seed: int = 0
    """Seeds the env's rng: the same seed gives the same sequence of unseeded resets."""
    hard_reset: bool = True
    """Rebuild the model on every reset (robosuite's default; 0.2-2 s). Needed for model-level
    randomisation such as Lift's cube size; False: soft reset in ms, model fixed at construction."""
    keep_render_context: bool = True
    """With cameras: a hard reset keeps the render context when the new model's meshes, textures
    and visual settings are the old one's (``actors.sim.render.RenderContextKeeper``: ~1 s of CPU
    less per episode on llvmpipe, the same pixels); False: a new context per hard reset."""
    object_mass_scale: float = 1.0
    """A different object (``actors.sim.variants``): every active object's mass and inertia times
    this after each reset, before the objects settle; 1: the task's own object."""

    def __post_init__(self) -> None:
        check_action_space(self.action_space)
        if not (np.isfinite(self.object_mass_scale) and self.object_mass_scale > 0):
            raise ValueError(
                f"object_mass_scale must be a positive number, got {self.object_mass_scale}"
            )

    @property
    def resolved_horizon(self) -> int:
        """``horizon`` or the task's default."""
        return default_horizon(self.task) if self.horizon is None else int(self.horizon)


def _controller_config(robot: str, controller: str, action_space: str = "delta") -> dict[str, Any]:
    import_robosuite()
    from robosuite.controllers import load_composite_controller_config, load_part_controller_config

    config = load_composite_controller_config(controller="BASIC", robot=robot)
    parts = config["body_parts"]  # robosuite 1.5 names the arm parts "right" and "left"
    for name in ("right", "left"):
        if name not in parts:
            continue
        if parts[name]["type"] != controller:
            new = load_part_controller_config(default_controller=controller)
            new["gripper"] = parts[name].get("gripper", {"type": "GRIP"})
            parts[name] = new
        configure(parts[name], action_space, controller)
    return config


def make_env(config: SimCellConfig) -> Any:
    """A robosuite env for ``config`` (blocks ~0.5-2 s while the model compiles)."""
    robosuite = import_robosuite()
    with_cameras = bool(config.cameras)
    height, width = config.camera_hw
    env = robosuite.make(
        config.task,
        robots=config.robot,
        controller_configs=_controller_config(config.robot, config.controller, config.action_space),
        has_renderer=False,
        has_offscreen_renderer=with_cameras,
        use_camera_obs=with_cameras,
        camera_names=list(config.cameras) if with_cameras else "agentview",
        camera_heights=height,
        camera_widths=width,
        control_freq=config.control_hz,
        horizon=config.resolved_horizon,
        ignore_done=True,
        hard_reset=config.hard_reset,
        seed=config.seed,
    )
    if with_cameras and config.cheap_render:  # every sim built from now on renders cheaply
        env.set_xml_processor(cheap_render_xml)
    return env


class RobosuiteCell:
    """One robosuite env behind the ``Cell`` protocol; steps actions immediately, in order."""

    def __init__(self, config: SimCellConfig):
        self.config = config
        self.env = make_env(config)
        self._model_xml, self._model_digest = "", ""
        self._set_model_xml(self.env.model.get_xml())
        self._raw_obs: dict[str, Any] | None = None
        self._obs_spec: dict[str, tuple[tuple[int, ...], str]] | None = None
        self._seed: int | None = None
        self._cheap_sim: Any = None
        self._keeper = (
            RenderContextKeeper(self.env) if config.cameras and config.keep_render_context else None
        )
        if self._keeper is not None:
            self._keeper.track()
        self.steps = 0
        """Actions executed since the last reset."""

    # -- properties ---------------------------------------------------------------------------
    @property
    def control_hz(self) -> float:
        """Policy steps per second."""
        return float(self.config.control_hz)

    @property
    def horizon(self) -> int:
        """Max steps per episode."""
        return self.config.resolved_horizon

    @property
    def action_space(self) -> str:
        """``delta`` or ``absolute`` (``actors.sim.action_space``)."""
        return self.config.action_space

    def from_delta(self, action: np.ndarray) -> np.ndarray:
        """This cell's action for the delta ``action`` (7,) from the current state: itself in a
        delta cell, the equivalent target in an absolute one. Scripted motion (demonstrators,
        reset skills) thinks in deltas and goes through here."""
        if self.config.action_space == "delta":
            return np.asarray(action, dtype=np.float64)
        return delta_to_absolute(self.env, action)

    @property
    def action_dim(self) -> int:
        """Da: length of one action."""
        return int(self.env.action_dim)

    @property
    def obs_spec(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Observation key -> (shape, dtype name), exactly what ``get_obs`` returns."""
        if self._obs_spec is None:
            raw = self._raw_obs if self._raw_obs is not None else self.env.observation_spec()
            obs = self._convert(raw)
            self._obs_spec = {k: (tuple(v.shape), v.dtype.name) for k, v in obs.items()}
        return dict(self._obs_spec)

    spec = obs_spec

    # -- episode control ----------------------------------------------------------------------
    def reset(
        self, initial_state: InitialState | None = None, *, seed: int | None = None
    ) -> dict[str, np.ndarray]:
        """Start an episode; returns its first observation. Blocks for the reset (ms to ~2 s).

        ``initial_state`` None: draw one from the env's own distribution, from the running rng
        stream or, when ``seed`` is given, from ``seed`` alone (reproducible per episode).
        Otherwise restore ``initial_state`` exactly (``seed`` must then be None): an initial
        state is data, never code. Its ``model_xml`` is only compared (``model_digest``) with the
        model this cell builds itself: the loaded one, else the one its own config builds for
        the state's seed (a model rebuild, 0.1-2 s; the running rng stream is left as it was).
        Only then are its vectors applied. ``ForeignModel`` (a ValueError) when the stored model
        is not one of those, naming what differed; the cell is then in a fresh state of its own
        model and stays usable.
        """
        if initial_state is None:
            hard = self.config.hard_reset
        else:
            self._check_restorable(initial_state, seed)
            hard = not self.has_model(initial_state.model_xml)
        if hard and self.config.cameras and self._keeper is None and self.env.sim is not None:
            # robosuite builds a new sim and render context. Free the old context now, with it
            # current: left to the collector it is freed later with the *new* context current,
            # deleting the new one's GL objects (garbage frames), and one rebuilt for cheap
            # rendering was never freed at all (measured: ~250 MB leaked per reset).
            release_render_context(self.env.sim._render_context_offscreen)
        refused = ""
        if initial_state is None:
            if seed is not None:
                self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            self.env.reset()
            self._scale_mass()
            _initial_state.settle(self.env)
            if self.config.hard_reset:
                self._set_model_xml(self.env.model.get_xml())
            self._seed = seed
        else:
            refused = self._restore(initial_state, rebuild=hard)
        if hard:
            # The old sim and its render context sit in reference cycles holding hundreds of MB
            # of C memory that never trigger Python's collector on their own.
            gc.collect()
        self._after_reset()
        if refused:
            raise _initial_state.ForeignModel(refused)
        return self.get_obs()

    def _check_restorable(self, state: InitialState, seed: int | None) -> None:
        """ValueError (ForeignModel for the model) before anything moves, when ``state`` can
        never be restored here."""
        if seed is not None:
            raise ValueError("pass either initial_state or seed, not both")
        if state.task != self.config.task:
            raise ValueError(f"initial state of {state.task!r} in a {self.config.task!r} cell")
        if state.seed is None and not self.has_model(state.model_xml):
            differs = _initial_state.model_difference(state.model_xml, self._model_xml)
            raise _initial_state.ForeignModel(
                "the initial state's model is not this cell's and it carries no seed to "
                f"rebuild it from ({differs})"
            )

    def _restore(self, state: InitialState, rebuild: bool) -> str:
        """Restore ``state``, first rebuilding the cell's own model for its seed when ``rebuild``;
        why it was refused ("" when restored; the cell is then in a fresh draw of its model)."""
        refused = ""
        if rebuild:
            assert state.seed is not None  # _check_restorable
            self._rebuild_model(state.seed)
            if not self.has_model(state.model_xml):
                differs = _initial_state.model_difference(state.model_xml, self._model_xml)
                refused = (
                    "the initial state's model differs from the one this cell builds for seed "
                    f"{state.seed} ({differs})"
                )
        if not refused:
            _initial_state.restore(self.env, state)
        self._scale_mass()
        if refused:
            _initial_state.settle(self.env)
        self._seed = state.seed
        return refused

    def _after_reset(self) -> None:
        if self.config.cameras and self.config.cheap_render and self.env.sim is not self._cheap_sim:
            # once per sim: hard resets build a new one
            apply_cheap_render(self.env.sim)
            self._cheap_sim = self.env.sim
        if self._keeper is not None:
            self._keeper.track()
        self.steps = 0
        self._raw_obs = self.env._get_observations(force_update=True)

    def _set_model_xml(self, xml: str) -> None:
        self._model_xml, self._model_digest = xml, _initial_state.model_digest(xml)

    def _rebuild_model(self, seed: int) -> None:
        """Build this cell's own model for ``seed`` (what a seeded hard reset builds), leaving
        the running rng stream where it was; then a fresh draw of that model."""
        env = self.env
        stream, hard = env.rng.bit_generator.state, env.hard_reset
        env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        env.hard_reset = True
        try:
            env.reset()
        finally:
            env.hard_reset = hard
            env.rng.bit_generator.state = stream
        self._set_model_xml(env.model.get_xml())

    def has_model(self, model_xml: str) -> bool:
        """Whether ``model_xml`` is the loaded model (``model_digest``)."""
        return _initial_state.model_digest(model_xml) == self._model_digest

    def load_trusted_model_xml(self, model_xml: str) -> None:
        """Compile ``model_xml`` with MuJoCo and make it the cell's model (0.2-2 s); a fresh
        reset of it follows. MuJoCo opens every file the XML names, so this is only for a model
        file the operator named on the command line (``autoil episodes import --format
        robomimic``), never for anything read from the store or the bus: those are initial
        states, restored by ``reset(initial_state)``."""
        if self.config.cameras and self._keeper is None and self.env.sim is not None:
            release_render_context(self.env.sim._render_context_offscreen)  # as in reset
        self.env.reset_from_xml_string(model_xml)
        self._set_model_xml(model_xml)
        _initial_state.settle(self.env)
        gc.collect()
        self._after_reset()

    def _scale_mass(self) -> None:
        """``object_mass_scale``: the active objects' bodies (a reset may have rebuilt the model,
        so from the nominal values each time)."""
        s = float(self.config.object_mass_scale)
        if s == 1.0:
            return
        from actors.sim.reset_skills import active_objects

        model = self.env.sim.model
        names = {o.name: o.root_body for o in self.env.model.mujoco_objects}
        nominal = getattr(self, "_nominal_mass", {})
        if getattr(self, "_mass_model", None) is not model._model:  # a new model: new nominals
            nominal = {}
        for name in active_objects(self.env):
            body = model.body_name2id(names[name])
            m0, i0 = nominal.setdefault(
                body, (float(model.body_mass[body]), np.array(model.body_inertia[body]))
            )
            model.body_mass[body] = m0 * s
            model.body_inertia[body] = i0 * s
        self._nominal_mass, self._mass_model = nominal, model._model

    def capture_initial_state(self) -> InitialState:
        """The current state as an ``InitialState``; call right after ``reset``."""
        if self.steps != 0:
            raise RuntimeError(
                f"capture_initial_state after {self.steps} steps; call it after reset"
            )
        return _initial_state.capture(self.env, self.config.task, self._model_xml, self._seed)

    def get_obs(self) -> dict[str, np.ndarray]:
        """Latest observation (see module docstring); never blocks."""
        if self._raw_obs is None:
            raise RuntimeError("get_obs before reset")
        return self._convert(self._raw_obs)

    def exec_actions(self, actions: np.ndarray, timestamps_ns: np.ndarray) -> None:
        """Step ``actions`` (Ta,Da) now, one env.step each; ``timestamps_ns`` (Ta,) int64 unused.

        Raises ValueError on a shape mismatch or non-finite action, RuntimeError past the horizon.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            raise ValueError(f"actions shape {actions.shape}, expected (Ta, {self.action_dim})")
        if np.shape(timestamps_ns) != (actions.shape[0],):
            raise ValueError(
                f"timestamps_ns shape {np.shape(timestamps_ns)} != ({actions.shape[0]},)"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError("non-finite action")
        if self._raw_obs is None:
            raise RuntimeError("exec_actions before reset")
        if self.steps + len(actions) > self.horizon:
            raise RuntimeError(f"{self.steps} + {len(actions)} steps exceed horizon {self.horizon}")
        for action in actions:
            self._raw_obs, _, _, _ = self.env.step(action)
            self.steps += 1

    def sim_state(self) -> np.ndarray:
        """(1 + nq + nv,) float64 flat MuJoCo state [time, qpos, qvel]."""
        return self.env.sim.get_state().flatten()

    def env_success(self) -> bool:
        """robosuite's own success check (``env._check_success()``)."""
        return bool(self.env._check_success())

    def stage_names(self) -> tuple[str, ...]:
        """The task's stages (actors.sim.stages), in order; empty: it has none."""
        from actors.sim.stages import stages_of

        return stages_of(self.config.task)

    def stages(self) -> dict[str, bool]:
        """Which of the task's stages hold now (actors.sim.stages.stage_flags)."""
        from actors.sim.stages import stage_flags

        return stage_flags(self.config.task, self.env)

    def privileged(self) -> dict[str, np.ndarray]:
        """True (noise-free) poses for demonstrators, float64, quaternions (x,y,z,w), metres.

        Always ``eef_pos`` (3,), ``eef_quat`` (4,), ``gripper_qpos`` (2,); per physical object
        ``<name>_pos``, ``<name>_quat``, ``<name>_size`` (half extents of its first geom) and one
        ``<name>_<site>_pos`` per named site; task fixtures (``peg1_pos``/``peg1_size`` and the
        same for peg2 in nut assembly, ``target_pos`` for PickPlace bins).
        """
        return privileged(self.env)

    def close(self) -> None:
        """Release the env and its render context."""
        if self._keeper is not None:
            self._keeper.release()
        self.env.close()

    # -- helpers ------------------------------------------------------------------------------
    def _convert(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        cams = {f"{c}_image" for c in self.config.cameras}
        modality = {name: o.modality for name, o in self.env._observables.items()}
        for key, value in raw.items():
            if key in cams:
                out[key] = upright(value)
            elif key == "object-state":
                out["object"] = np.asarray(value, dtype=np.float32)
            elif key.endswith("-state") or modality.get(key) in ("object", "image"):
                continue
            else:
                out[key] = np.asarray(value, dtype=np.float32).reshape(-1)
        return out
