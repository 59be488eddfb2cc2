"""An actor's telemetry hook: camera frames, end-effector pose and path, actions, outcomes.

The collector calls :meth:`ActorTelemetry.begin` / :meth:`end` around an episode and the
episode loop calls :meth:`step` after every executed action. ``step`` keeps a reference to the
step's end-effector position (for the episode's path) and, at most ``step_hz`` / ``image_hz``
times a second, queues a sample on the publisher; it never blocks. Streams: see
:mod:`telemetry`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from telemetry.publisher import PublisherConfig, TelemetryPublisher


@dataclass(frozen=True)
class ActorTelemetryConfig:
    """Rates and keys of an actor's telemetry."""

    step_hz: float = 20.0
    """``step`` samples (pose, action) per second at most."""
    image_hz: float = 5.0
    """``camera`` samples per second at most (all cameras in one sample)."""
    eef_pos_key: str = "robot0_eef_pos"
    eef_quat_key: str = "robot0_eef_quat"
    spool_every_s: float = 1.0
    """Period of the ``spool`` stream (when a spool is given)."""


class ActorTelemetry:
    """Telemetry of one cell. ``cameras``: camera names whose ``<camera>_image`` to send."""

    def __init__(
        self,
        publisher: TelemetryPublisher,
        cameras: tuple[str, ...] = (),
        cfg: ActorTelemetryConfig | None = None,
    ):
        self.pub, self.cfg = publisher, cfg or ActorTelemetryConfig()
        self.image_keys = tuple((c, f"{c}_image") for c in cameras)
        self._step_s = 1.0 / self.cfg.step_hz if self.cfg.step_hz > 0 else float("inf")
        self._image_s = 1.0 / self.cfg.image_hz if self.cfg.image_hz > 0 else float("inf")
        self._path: list[np.ndarray] = []

    def begin(self, episode_id: str, policy_version: str) -> None:
        """An episode starts (after its reset)."""
        self._path = []
        self.pub.emit("policy", text=str(policy_version))

    def step(self, step: int, obs: Mapping[str, np.ndarray], action: np.ndarray) -> None:
        """After one executed action: ``obs`` is the observation it was chosen from."""
        pos = obs.get(self.cfg.eef_pos_key)
        if pos is not None:
            self._path.append(pos)
        if self.pub.due("step", self._step_s):
            arrays = {"action": np.array(action, dtype=np.float32)}
            if pos is not None:
                arrays["eef_pos"] = np.array(pos, dtype=np.float32)
            quat = obs.get(self.cfg.eef_quat_key)
            if quat is not None:
                arrays["eef_quat"] = np.array(quat, dtype=np.float32)
            self.pub.emit("step", scalars={"step": float(step)}, arrays=arrays)
        if self.image_keys and self.pub.due("camera", self._image_s):
            images = {c: obs[k] for c, k in self.image_keys if k in obs}
            if images:
                self.pub.emit("camera", images=images, scalars={"step": float(step)})

    def end(self, episode_id: str, n_steps: int, env_success: bool | None, wall_s: float) -> None:
        """The episode ended: outcome and the whole end-effector path (n,3)."""
        path = (
            np.asarray(self._path, dtype=np.float32).reshape(-1, 3)
            if self._path
            else np.zeros((0, 3), np.float32)
        )
        self._path = []
        success = -1.0 if env_success is None else float(env_success)
        self.pub.emit(
            "episode",
            text=episode_id,
            arrays={"eef_path": path},
            scalars={
                "success": success,
                "n_steps": float(n_steps),
                "wall_s": float(wall_s),
                "steps_per_s": n_steps / wall_s if wall_s > 0 else 0.0,
            },
        )

    def watch_spool(self, stats: Callable[[], Mapping[str, Any]]) -> None:
        """Publish ``stats()["backlog_episodes"|"backlog_bytes"]`` on ``spool`` (background)."""
        self.pub.every(
            self.cfg.spool_every_s,
            "spool",
            lambda: {k: float(stats()[k]) for k in ("backlog_episodes", "backlog_bytes")},
        )

    def close(self) -> None:
        self.pub.close()


def actor_telemetry(
    bus: Any,
    cell: str,
    cameras: tuple[str, ...] = (),
    cfg: ActorTelemetryConfig | None = None,
    publisher_cfg: PublisherConfig | None = None,
) -> ActorTelemetry:
    """The telemetry hook of cell ``cell`` on ``bus`` (its own publisher thread)."""
    return ActorTelemetry(TelemetryPublisher(bus, cell, publisher_cfg), cameras, cfg)
