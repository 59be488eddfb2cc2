"""``[success]`` configuration of ``autoil success`` (frozen dataclasses, TOML table ``[success]``).

Example (``configs/*.toml``)::

    [success]
    detectors = { Lift = "pixel", NutAssemblySquare = "env" }
    classifiers = { Lift = "runs/success/lift.safetensors" }
    [success.pixel.Lift]
    region = [0.0, 0.42, 0.0, 1.0]
    gripper = "closed"
    [success.stationarity]
    window = 50
"""

from __future__ import annotations

import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from bus.errors import ConfigError
from bus.keys import check_id

DETECTOR_NAMES = ("env", "pixel", "classifier", "human")


@dataclass(frozen=True)
class PixelRuleConfig:
    """The study's scripted rule: a colour inside an image region of the final frame(s), plus the
    gripper state over the last steps. The defaults are tuned for Lift (red cube, agentview)."""

    camera: str = "agentview_image"
    """Observation key of the camera image (H,W,3 uint8, upright)."""
    colour_space: Literal["hsv", "rgb"] = "hsv"
    """How ``lower``/``upper`` are read: HSV (H in degrees [0, 360), S and V in [0, 1]) or RGB
    (0..255 per channel)."""
    lower: tuple[float, float, float] = (330.0, 0.45, 0.30)
    """Lower bound per channel. In HSV a hue lower bound above the upper one wraps through 0
    (red: 330..20 degrees)."""
    upper: tuple[float, float, float] = (20.0, 1.0, 1.0)
    """Upper bound per channel (inclusive)."""
    region: tuple[float, float, float, float] = (0.0, 0.42, 0.0, 1.0)
    """(row0, row1, col0, col1) as fractions of the image height/width: the pixels that count.
    Lift: the band of the agentview image above the table, where only a lifted cube appears."""
    min_pixels: int = 2
    """Matching pixels inside the region needed per frame (at the image's own resolution)."""
    last_frames: int = 1
    """How many final frames must each satisfy the colour condition."""
    gripper: Literal["open", "closed", "any"] = "closed"
    """Gripper condition over the last ``gripper_steps`` actions (Lift holds the cube: closed)."""
    gripper_steps: int = 5
    """k: the number of final steps the gripper condition must hold for."""
    gripper_action_index: int = -1
    """Index of the gripper command in the action vector (robosuite: last; > 0 closes)."""

    def __post_init__(self) -> None:
        r0, r1, c0, c1 = self.region
        if not (0.0 <= r0 < r1 <= 1.0 and 0.0 <= c0 < c1 <= 1.0):
            raise ConfigError(f"success.pixel.region {self.region} must be fractions r0<r1, c0<c1")
        if self.min_pixels < 1 or self.last_frames < 1 or self.gripper_steps < 1:
            raise ConfigError("success.pixel: min_pixels, last_frames, gripper_steps must be >= 1")


@dataclass(frozen=True)
class StationarityConfig:
    """Rolling success rates and the drop alarm (see :mod:`success.stationarity`)."""

    window: int = 50
    """Outcomes per window (the baseline window and the rolling recent window)."""
    min_count: int = 20
    """The recent window needs at least this many outcomes before the test runs."""
    z_alarm: float = 2.33
    """Raise when the one-sided two-proportion z statistic reaches this (~p < 0.01)."""
    z_clear: float = 1.0
    """Clear a raised alarm when z falls below this (hysteresis)."""
    min_drop: float = 0.10
    """...and only when the rate dropped by at least this much (absolute)."""
    publish_every_s: float = 2.0
    """Period of the rolling-rate ``Telemetry``."""

    def __post_init__(self) -> None:
        if self.window < 2 or not 1 <= self.min_count <= self.window:
            raise ConfigError("success.stationarity: need window >= 2 and 1 <= min_count <= window")
        if not self.z_clear < self.z_alarm:
            raise ConfigError("success.stationarity: z_clear must be below z_alarm")
        if not 0.0 <= self.min_drop < 1.0 or self.publish_every_s <= 0:
            raise ConfigError("success.stationarity: min_drop in [0,1), publish_every_s > 0")


def _default_detectors() -> Mapping[str, str]:
    return types.MappingProxyType({"Lift": "env", "NutAssemblySquare": "env"})


def _default_pixel() -> Mapping[str, PixelRuleConfig]:
    return types.MappingProxyType({"Lift": PixelRuleConfig()})


@dataclass(frozen=True)
class SuccessConfig:
    """The success service (TOML ``[success]``; ``--id`` overrides ``node_id``)."""

    node_id: str = "success-0"
    """Id on the bus: liveliness ``alive/success/{node_id}``, status queryable, alarms key."""
    detectors: Mapping[str, str] = field(default_factory=_default_detectors)
    """Task -> detector name (``env``, ``pixel``, ``classifier`` or ``human``). ``human``
    tasks are left for ``autoil label``."""
    default_detector: str = ""
    """Detector for tasks not in ``detectors``; "" tags them ``error`` (no detector)."""
    pixel: Mapping[str, PixelRuleConfig] = field(default_factory=_default_pixel)
    """Task -> pixel rule parameters (a task using ``pixel`` must have an entry)."""
    classifiers: Mapping[str, str] = field(default_factory=dict)
    """Task -> classifier checkpoint (``.safetensors`` with its ``.json`` sidecar)."""
    stationarity: StationarityConfig = field(default_factory=StationarityConfig)
    queue_size: int = 256
    """Committed events waiting for the worker; more are counted as overflow and caught up by
    listing the store's untagged episodes."""
    fetch_timeout_s: float = 10.0
    """Timeout of each blob query when fetching an episode."""
    fetch_attempts: int = 3
    """Tries of one episode's fetch in one go when it fails transiently (a timeout, the store
    answered ``io``/``busy``...), ``fetch_backoff_s`` apart (doubling); after the last the
    episode gets no tag and is *deferred*: a later reconciliation pass tries it again (never an
    ``error`` tag for a read that failed)."""
    fetch_backoff_s: float = 0.2
    """First wait between two tries of a fetch; doubles per try, and per deferral of an episode
    (and per re-detection of an ``error``-tagged one) up to ``retry_max_backoff_s``."""
    retry_max_backoff_s: float = 60.0
    """Longest wait before a deferred or error-tagged episode is tried again."""
    error_retries: int = 3
    """Times the reconciliation re-detects an episode whose newest tag is ``error`` (one from an
    older run's failed read, or an undecodable file) before it leaves it (per process)."""
    catchup_page_rows: int = 500
    """Rows per page of a catch-up pass's listing (paged by the listing's keyset cursor)."""
    backfill_on_start: bool = True
    """At start (and after an overflow) tag the store's untagged episodes."""
    reconcile_every_s: float = 10.0
    """Also list the store's untagged episodes this often and tag (or re-publish the tag of)
    each: a tag put while no store was up, or a catch-up no store answered, is not lost (tags
    are at-least-once); the same pass re-detects ``error``-tagged episodes (``error_retries``).
    0: only at start, after an overflow, and when a deferred episode is due."""

    def __post_init__(self) -> None:
        check_id(self.node_id, "success.node_id")
        for task, name in self.detectors.items():
            if name not in DETECTOR_NAMES:
                raise ConfigError(f"success.detectors.{task}: {name!r} not in {DETECTOR_NAMES}")
            if name == "pixel" and task not in self.pixel:
                raise ConfigError(f"success.detectors.{task} = pixel needs [success.pixel.{task}]")
            if name == "classifier" and task not in self.classifiers:
                raise ConfigError(
                    f"success.detectors.{task} = classifier needs success.classifiers.{task}"
                )
        if self.default_detector not in ("", "env"):
            raise ConfigError('success.default_detector must be "" or "env"')
        if self.queue_size < 1 or self.fetch_timeout_s <= 0:
            raise ConfigError("success.queue_size >= 1 and fetch_timeout_s > 0 required")
        if self.fetch_attempts < 1 or self.error_retries < 0:
            raise ConfigError("success.fetch_attempts >= 1 and error_retries >= 0 required")
        if not 1 <= self.catchup_page_rows <= 10_000:
            raise ConfigError("success.catchup_page_rows must be in [1, 10000]")
        if not 0 < self.fetch_backoff_s <= self.retry_max_backoff_s:
            raise ConfigError("success: need 0 < fetch_backoff_s <= retry_max_backoff_s")
        if self.reconcile_every_s < 0:
            raise ConfigError("success.reconcile_every_s must be >= 0 (0: off)")

    def detector_for(self, task: str) -> str | None:
        """The detector name for ``task``; None when it has none."""
        return self.detectors.get(task) or self.default_detector or None
