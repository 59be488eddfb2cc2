"""One episode of the actor loop: get_obs -> policy -> exec_actions, recorded step by step.

The loop is the same for simulated and real cells. For every executed action it records the
observation that preceded it (with its monotonic time) and, in simulation, the flat simulator
state before the action. Action chunking: the policy returns (k, Da); at most
``n_action_steps`` of them are executed before the policy is asked again (DP's Ta).

Success rules (``EpisodeLimits.success_rule``): ``any`` counts an episode a success when the
simulator reports success at any step within the horizon and stops it there (robomimic's rollout
loop breaks on the first success; Diffusion Policy's runners score the max reward over the
rollout: the same outcome); ``final`` is the success at the last executed step, the episode
stopping once ``success_steps`` consecutive steps succeeded (this project's original rule, still
the collection default: it keeps a few frames after success).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

from actors.recorder import EpisodeRecorder
from actors.sim.stages import StageTracker


class StepTelemetry(Protocol):
    """Sees every executed action (e.g. ``telemetry.actor.ActorTelemetry``); never blocks."""

    def step(self, step: int, obs: dict[str, np.ndarray], action: np.ndarray) -> None: ...


@dataclass(frozen=True)
class EpisodeLimits:
    """When an episode ends."""

    max_steps: int
    """Horizon: at most this many actions."""
    n_action_steps: int = 8
    """Ta: actions executed from one prediction before predicting again."""
    n_obs_steps: int = 2
    """To: observations handed to the policy (oldest first; padded by repeating the first)."""
    success_steps: int = 3
    """``final``: stop once the simulator reports success for this many consecutive steps
    (0: never)."""
    give_up_steps: int = 40
    """A policy that says it is done without success gets this many more steps."""
    success_rule: Literal["any", "final"] = "final"
    """``any``: success at any step, stopping at the first; ``final``: success at the last step
    (see the module docstring)."""

    def __post_init__(self) -> None:
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(
                f"success_rule must be one of {SUCCESS_RULES}, got {self.success_rule!r}"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


SUCCESS_RULES = ("any", "final")
"""The success rules an episode can be scored by (module docstring)."""


@dataclass(frozen=True)
class EpisodeOutcome:
    n_steps: int
    env_success: bool | None
    """Success by the limits' rule; None when the cell cannot tell."""
    wall_s: float
    policy_s: float
    """Time spent inside ``predict_action``, seconds."""
    success_step: int | None = None
    """The first step (1-based) after which the simulator reported success; None: never."""
    stages: str | None = None
    """The task's stages reached, ``"grasped=12,lifted=30"`` (actors.sim.stages); None: the cell
    has no stages to report."""


def _obs_history(buf: deque, n: int) -> list:
    items = list(buf)
    return [items[0]] * (n - len(items)) + items


def run_episode(
    cell: Any,
    policy: Any,
    recorder: EpisodeRecorder,
    limits: EpisodeLimits,
    *,
    record_state: bool = True,
    on_step: Callable[[], None] | None = None,
    telemetry: StepTelemetry | None = None,
) -> EpisodeOutcome:
    """Run one episode from the cell's current (freshly reset) state; blocks until it ends.

    ``cell`` is a Cell; ``sim_state()`` and ``env_success()`` are used when it has them.
    ``recorder`` must have been ``begin``-ed; the caller ``finish``-es it with the metadata.
    ``on_step`` is called after every executed action (e.g. a heartbeat tick); keep it cheap.
    ``telemetry.step(i, obs, action)`` likewise (it must not block; None: no cost at all).
    """
    sim_state = getattr(cell, "sim_state", None) if record_state else None
    success_fn = getattr(cell, "env_success", None)
    names = cell.stage_names() if hasattr(cell, "stage_names") else ()
    tracker = StageTracker(names) if names else None
    has_done = hasattr(policy, "done")
    policy.reset()
    history: deque = deque(maxlen=limits.n_obs_steps)
    t_start = time.monotonic()
    policy_s, steps, streak, done_steps = 0.0, 0, 0, 0
    success: bool | None = None
    first: int | None = None
    any_rule = limits.success_rule == "any"
    while steps < limits.max_steps:
        obs = cell.get_obs()
        history.append(obs)
        t0 = time.monotonic()
        # float32 is what travels and is replayed: execute exactly that
        chunk = np.asarray(
            policy.predict_action(_obs_history(history, limits.n_obs_steps)), dtype=np.float32
        )
        policy_s += time.monotonic() - t0
        stop = False
        for i, action in enumerate(chunk[: limits.n_action_steps]):
            if i > 0:  # the observation after the previous action of this chunk
                obs = cell.get_obs()
                history.append(obs)
            t_ns = time.monotonic_ns()
            state = sim_state() if sim_state is not None else None
            cell.exec_actions(action[None], np.array([t_ns], dtype=np.int64))
            recorder.add(t_ns, obs, action, state)
            steps += 1
            if on_step is not None:
                on_step()
            if telemetry is not None:
                telemetry.step(steps, obs, action)
            if tracker is not None:
                tracker.update(steps, cell.stages())
            if success_fn is not None:
                success = bool(success_fn())
                if success and first is None:
                    first = steps
            if not has_done or policy.done:  # a scripted operator must also say it is done
                done_steps += 1
                streak = streak + 1 if success else 0
            stop = (
                (any_rule and first is not None)
                or (limits.success_steps > 0 and streak >= limits.success_steps)
                or (has_done and streak == 0 and done_steps >= limits.give_up_steps)
            )
            if stop or steps >= limits.max_steps:
                break
        if stop:
            break
    if any_rule and success is not None:
        success = first is not None
    stages = None if tracker is None else tracker.text()
    return EpisodeOutcome(steps, success, time.monotonic() - t_start, policy_s, first, stages)
