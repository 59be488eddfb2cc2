"""Scripted demonstrators: privileged-state waypoint state machines on OSC_POSE delta actions.

A demonstrator stands in for a human teleoperator. Each episode it draws a ``Style`` (speed,
hesitations, think pauses, aiming errors, action noise) from its rng, scaled by
``DemoConfig.quality``: 1.0 is a crisp expert; lower is slower, hesitates more, aims worse and
fails more often. Actions are (7,) for Panda + OSC_POSE: delta position (x 0.05 m), delta
axis-angle (x 0.5 rad), gripper (-1 open, +1 closed), all in [-1, 1] in the world/base frame.

``run_demo_episode`` drives one episode in a ``RobosuiteCell`` and returns a ``DemoRollout``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

OPEN, CLOSED = -1.0, 1.0
"""Gripper action values."""
POS_SCALE_M, ROT_SCALE_RAD = 0.05, 0.5
"""OSC_POSE output scale: an action of 1 moves the goal by this much."""
DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
"""Top-down gripper orientation whose finger (closing) axis is world x (yaw 0)."""


@dataclass(frozen=True)
class DemoConfig:
    """How a demonstrator behaves."""

    quality: float = 0.9
    """1.0 crisp expert; lower = slower, more hesitation, bigger errors, more failures (>= 0)."""
    seed: int = 0
    """Base seed: episode ``i`` of a bench or collection run uses ``seed + i``."""
    control_hz: float = 20.0
    """Steps per second, for ``operator_seconds``."""


@dataclass(frozen=True)
class Style:
    """One episode's operator style, drawn by ``draw_style``."""

    speed: float
    """Max translation action (1 = 5 cm goal shift per step)."""
    gain: float
    """Proportional gain from pose error to action."""
    pause_prob: float
    """Per-step chance of a hesitation (motion stops, gripper held)."""
    pause_steps: tuple[int, int]
    """Hesitation length range [lo, hi) in steps."""
    think_s: float
    """Mean operator think time added at each phase change, seconds (no sim steps)."""
    noise: float
    """Std of Gaussian action noise on the motion dims (action units)."""
    aim_m: float
    """Std of aiming errors (grasp point, placement), metres."""
    aim_yaw_rad: float
    """Std of yaw aiming errors, radians."""
    overshoot_m: float
    """Approach overshoot past a hover waypoint, metres, corrected afterwards."""


def draw_style(rng: np.random.Generator, quality: float) -> Style:
    """A random operator style; its spread and sloppiness grow as ``quality`` drops."""
    s = float(np.clip(1.0 - quality, 0.0, 1.0))
    lo_pause = 2
    return Style(
        speed=float(np.clip(rng.normal(0.9 - 0.5 * s, 0.05 + 0.1 * s), 0.25, 1.0)),
        gain=float(np.clip(rng.normal(1.5 - 0.6 * s, 0.15), 0.6, 2.0)),
        pause_prob=float(rng.uniform(0.0, 0.01 + 0.12 * s)),
        pause_steps=(lo_pause, lo_pause + 2 + int(round(14 * s))),
        think_s=float(rng.uniform(0.1, 0.4 + 2.5 * s)),
        noise=float(0.01 + 0.25 * s),
        aim_m=float(0.001 + 0.02 * s),
        aim_yaw_rad=float(np.radians(1.0 + 15.0 * s)),
        overshoot_m=float(rng.uniform(0.0, 0.005 + 0.05 * s)),
    )


@runtime_checkable
class Demonstrator(Protocol):
    """Scripted operator: privileged state in, one action out per step."""

    operator_seconds: float
    """Simulated operator time so far this episode: steps / control_hz plus think pauses."""
    done: bool
    """True once the demonstrator considers the task complete (e.g. released and retreated)."""

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode; draws this episode's style from ``rng``."""

    def act(self, privileged: dict[str, np.ndarray], obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """One action (Da,) float64 in [-1, 1]."""


def yaw_of(rot: Rotation) -> float:
    """Yaw (rad) of a top-down gripper's finger axis (its local x axis) in the world."""
    x = rot.as_matrix()[:, 0]
    return float(np.arctan2(x[1], x[0]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """``angle`` wrapped into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


class WaypointDemonstrator:
    """Shared machinery: phases, hesitations, think time, noise, servoing to a pose.

    Subclasses implement ``_plan(rng)`` (per-episode choices) and ``_step(priv) -> action``,
    calling ``_goto`` to servo and ``_advance`` to change phase.
    """

    def __init__(self, config: DemoConfig):
        self.config = config
        self.done = False
        self.phase = ""
        self.steps = 0
        self.phase_steps = 0
        self._think_s = 0.0
        self._pause_left = 0
        self._grip = OPEN
        self._precise = False
        self.rng = np.random.default_rng(config.seed)
        self.style = draw_style(self.rng, config.quality)

    @property
    def operator_seconds(self) -> float:
        """Steps / control_hz plus accumulated think pauses, seconds."""
        return self.steps / self.config.control_hz + self._think_s

    def reset(self, rng: np.random.Generator) -> None:
        """New episode: fresh style and plan from ``rng``."""
        self.rng = rng
        self.style = draw_style(rng, self.config.quality)
        self.done = False
        self.steps = 0
        self._think_s = 0.0
        self._pause_left = 0
        self._grip = OPEN
        self._plan(rng)

    def act(self, privileged: dict[str, np.ndarray], obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """One (7,) action; hesitations output zero motion with the gripper held."""
        self.steps += 1
        self.phase_steps += 1
        if self._pause_left > 0:
            self._pause_left -= 1
            return self._hold()
        if not self._precise and self.rng.random() < self.style.pause_prob:
            self._pause_left = int(self.rng.integers(*self.style.pause_steps))
            return self._hold()
        action = np.asarray(self._step(privileged), dtype=np.float64)
        noise = self.style.noise * (0.3 if self._precise else 1.0)
        action[:6] += self.rng.normal(0.0, noise, 6) * np.repeat([1.0, 0.5], 3)
        return np.clip(action, -1.0, 1.0)

    # -- for subclasses -------------------------------------------------------------------------
    def _plan(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _step(self, priv: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def _advance(self, phase: str, precise: bool = False) -> None:
        """Enter ``phase``; the operator thinks for a random moment first (adds time, no steps)."""
        self.phase = phase
        self.phase_steps = 0
        self._precise = precise
        self._think_s += float(self.rng.exponential(self.style.think_s))

    def _goto(
        self,
        priv: dict[str, np.ndarray],
        pos: np.ndarray,
        yaw: float,
        grip: float,
        speed: float = 1.0,
        rot_speed: float = 1.0,
    ) -> tuple[np.ndarray, float, float]:
        """Servo towards ``pos`` (3,) m and finger yaw ``yaw`` rad; returns (action, pos err m,
        yaw err rad). ``speed`` scales the style's max speed (e.g. 0.4 for careful moves);
        ``rot_speed`` caps the rotation action."""
        self._grip = grip
        err = np.asarray(pos, dtype=np.float64) - priv["eef_pos"]
        cur = Rotation.from_quat(priv["eef_quat"])
        target = Rotation.from_matrix(Rotation.from_euler("z", yaw).as_matrix() @ DOWN)
        rotvec = (target * cur.inv()).as_rotvec()
        vmax = self.style.speed * speed
        a_pos = err / POS_SCALE_M * self.style.gain
        norm = np.linalg.norm(a_pos)
        if norm > vmax:
            a_pos *= vmax / norm
        a_rot = np.clip(rotvec / ROT_SCALE_RAD * self.style.gain, -rot_speed, rot_speed)
        action = np.concatenate([a_pos, a_rot, [grip]])
        return action, float(np.linalg.norm(err)), float(abs(wrap(yaw - yaw_of(cur))))

    def _hold(self) -> np.ndarray:
        return np.array([0.0] * 6 + [self._grip])


@dataclass
class DemoRollout:
    """One scripted episode, as ``run_demo_episode`` returns it."""

    obs: list[dict[str, np.ndarray]]
    """N observations; obs[i] was seen before actions[i]."""
    actions: np.ndarray
    """(N, Da) float64 actions executed."""
    states: np.ndarray
    """(N, S) float64 flat sim states; states[i] is the state before actions[i]."""
    success: bool
    """``env_success()`` at the end of the episode."""
    operator_seconds: float
    """Simulated operator time for the episode, seconds."""
    n_steps: int
    """N."""
    initial_state: Any
    """``InitialState`` captured right after the reset."""


def run_demo_episode(
    cell: Any,
    demonstrator: Demonstrator,
    rng: np.random.Generator,
    max_steps: int | None = None,
    *,
    seed: int | None = None,
    initial_state: Any = None,
    success_steps: int = 3,
    give_up_steps: int = 40,
) -> DemoRollout:
    """Reset ``cell`` (to ``initial_state``, or sampled with ``seed``) and run one episode.

    Stops when the demonstrator is done and ``env_success()`` has held for ``success_steps``
    consecutive steps, when it has been done for ``give_up_steps`` steps without success, or at
    ``max_steps`` (default: the cell's horizon). Blocks for the whole episode.
    """
    max_steps = cell.horizon if max_steps is None else min(int(max_steps), cell.horizon)
    obs = cell.reset(initial_state) if initial_state is not None else cell.reset(seed=seed)
    init = cell.capture_initial_state()
    demonstrator.reset(rng)
    obs_list, actions, states = [], [], []
    streak = done_steps = 0
    while len(actions) < max_steps:
        obs_list.append(obs)
        states.append(cell.sim_state())
        action = demonstrator.act(cell.privileged(), obs)
        actions.append(action)
        cell.exec_actions(action[None], np.array([time.monotonic_ns()], dtype=np.int64))
        obs = cell.get_obs()
        if demonstrator.done:
            done_steps += 1
            streak = streak + 1 if cell.env_success() else 0
            if streak >= success_steps or (streak == 0 and done_steps >= give_up_steps):
                break
    return DemoRollout(
        obs=obs_list,
        actions=np.array(actions, dtype=np.float64).reshape(len(actions), -1),
        states=np.array(states, dtype=np.float64),
        success=cell.env_success(),
        operator_seconds=float(demonstrator.operator_seconds),
        n_steps=len(actions),
        initial_state=init,
    )
