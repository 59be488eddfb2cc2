"""Collecting episodes in one cell: reset -> capture the initial state -> run -> record -> finish.

Shared by ``autoil demo`` (scripted or teleoperated "human" demonstrations) and ``autoil actor``
(any policy, fed by reset plans). The collector builds each episode's metadata (unique episode id
chosen here, source, round, policy version, simulator ground truth, operator time, the cell config
as JSON so that ``autoil episodes replay`` can rebuild the cell).
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import time
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

from actors.recorder import EpisodeRecorder
from actors.runner import EpisodeLimits, EpisodeOutcome, run_episode
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.sim.wire import from_wire, to_wire
from bus import messages as m
from bus.keys import check_id


def new_episode_id(cell: str) -> str:
    """Unique across cells, processes and restarts: cell, wall-clock ms, 48 random bits."""
    return check_id(f"{cell}-{time.time_ns() // 1_000_000:x}-{secrets.token_hex(6)}", "episode_id")


def cell_config_json(config: SimCellConfig) -> str:
    return json.dumps(dataclasses.asdict(config), sort_keys=True)


def cell_config_from_json(text: str) -> SimCellConfig:
    """Rebuild a SimCellConfig from an episode's ``extra["cell_config"]`` (lists -> tuples)."""
    raw = json.loads(text)
    fields = {f.name for f in dataclasses.fields(SimCellConfig)}
    unknown = set(raw) - fields
    if unknown:
        raise ValueError(f"cell config has unknown keys {sorted(unknown)}")
    for key in ("cameras", "camera_hw"):
        if key in raw:
            raw[key] = tuple(raw[key])
    return SimCellConfig(**raw)


@dataclass(frozen=True)
class EpisodeSummary:
    episode_id: str
    n_steps: int
    env_success: bool | None
    operator_s: float
    wall_s: float
    seed: int | None


@dataclass(frozen=True)
class CollectorIdentity:
    """Who collects: recorded in every episode's metadata."""

    cell: str
    source: str = "human"
    run_id: str = "adhoc"
    round: int = 0
    config_hash: str = ""
    collection: str = ""
    """``meta.extra["collection"]`` when set (what the collection is for: ``actor.collection``)."""
    variant: str = ""
    """``meta.extra["variant"]`` when set (``actors.sim.variants``)."""


RESET_MAX_S = 120.0
"""Longest a reset (a hard reset rebuilds the simulator and its render context) may take before a
heartbeat reports the cell stalled; seconds on a quiet machine, several times that on a loaded
one."""
FINISH_MAX_S = 120.0
"""Likewise for encoding an episode and handing it to the spool (fsync included)."""

BusyHook = Callable[[str, float], AbstractContextManager[None]]


def _not_watched(_state: str, _max_s: float) -> AbstractContextManager[None]:
    return nullcontext()


class Collector:
    """Runs and records episodes of one policy in one simulated cell."""

    def __init__(
        self,
        cell: RobosuiteCell,
        policy: Any,
        recorder: EpisodeRecorder,
        identity: CollectorIdentity,
        limits: EpisodeLimits,
        on_step: Callable[[], None] | None = None,
        telemetry: Any | None = None,
        busy: BusyHook | None = None,
        object_xy_scale: float = 1.0,
    ):
        """``telemetry``: an optional hook with ``begin(episode_id, policy_version)``,
        ``step(i, obs, action)`` and ``end(episode_id, n_steps, env_success, wall_s)``
        (``telemetry.actor.ActorTelemetry``); None costs nothing. ``on_step`` runs after every
        action; ``busy(state, max_s)`` wraps the steps that cannot call it (reset, finishing the
        episode), e.g. ``bus.liveness.Heartbeat.busy``. ``object_xy_scale``: episodes drawn
        with a seed start from rho'_0 (``actors.sim.starts.scale_objects``), not rho_0."""
        self.cell, self.policy, self.recorder = cell, policy, recorder
        self.identity, self.limits, self.on_step = identity, limits, on_step
        self.telemetry = telemetry
        self.busy = busy or _not_watched
        self.object_xy_scale = float(object_xy_scale)

    def run_one(
        self,
        *,
        seed: int | None = None,
        initial_state: m.InitialState | None = None,
        extra: Mapping[str, str] | None = None,
    ) -> EpisodeSummary:
        """One episode from ``initial_state`` (restored exactly) or drawn with ``seed``;
        ``extra`` entries are added to the episode's ``meta.extra`` (e.g. its reset plan)."""
        with self.busy("resetting", RESET_MAX_S):
            if initial_state is not None:
                self.cell.reset(from_wire(initial_state))
            else:
                self.cell.reset(seed=seed)
                if self.object_xy_scale != 1.0:
                    from actors.sim.starts import scale_objects

                    scale_objects(self.cell, self.object_xy_scale)
            init = to_wire(self.cell.capture_initial_state())
        # a scripted operator's style follows the episode's start, not the cell's history: the
        # same initial state gets the same demonstration whichever cell a reset plan reaches
        start_seed = seed if seed is not None else init.seed
        if hasattr(self.policy, "reseed") and start_seed is not None:
            self.policy.reseed(start_seed)
        episode_id = new_episode_id(self.identity.cell)
        started = time.time_ns()
        self.recorder.begin(episode_id)
        tel = self.telemetry
        if tel is not None:
            tel.begin(episode_id, getattr(self.policy, "version", "none"))
        try:
            outcome = run_episode(
                self.cell,
                self.policy,
                self.recorder,
                self.limits,
                on_step=self.on_step,
                telemetry=tel,
            )
        except BaseException:
            self.recorder.abandon()
            raise
        if tel is not None:
            tel.end(episode_id, outcome.n_steps, outcome.env_success, outcome.wall_s)
        meta = self._meta(episode_id, outcome, init, started, extra or {})
        with self.busy("recording", FINISH_MAX_S):
            self.recorder.finish(meta, init)
        return EpisodeSummary(
            episode_id,
            outcome.n_steps,
            outcome.env_success,
            meta.operator_s,
            outcome.wall_s,
            init.seed,
        )

    def _meta(
        self,
        episode_id: str,
        outcome: EpisodeOutcome,
        init: m.InitialState,
        started: int,
        extra: Mapping[str, str],
    ) -> m.EpisodeMeta:
        ident = self.identity
        operator_s = getattr(self.policy, "operator_seconds", None)
        if operator_s is None:  # a person at a teleop device: wall time is their time
            operator_s = outcome.wall_s if ident.source == "human" else 0.0
        return m.EpisodeMeta(
            episode_id=episode_id,
            task=self.cell.config.task,
            cell=ident.cell,
            source=ident.source,
            n_steps=outcome.n_steps,
            policy_version=getattr(self.policy, "version", "none"),
            env_success=outcome.env_success,
            seed=init.seed,
            round=ident.round,
            run_id=ident.run_id,
            config_hash=ident.config_hash,
            control_hz=self.cell.control_hz,
            operator_s=float(operator_s),
            started_unix_ns=started,
            ended_unix_ns=time.time_ns(),
            extra={
                "cell_config": cell_config_json(self.cell.config),
                "policy_s": f"{outcome.policy_s:.4f}",
                "wall_s": f"{outcome.wall_s:.4f}",
                **({"stages": outcome.stages} if outcome.stages is not None else {}),
                **({"collection": ident.collection} if ident.collection else {}),
                **({"variant": ident.variant} if ident.variant else {}),
                **extra,
            },
        )
