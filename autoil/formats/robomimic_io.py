"""robomimic HDF5 datasets <-> autoil episodes: the shared layout, env metadata and errors.

``autoil episodes export --format robomimic`` (:mod:`autoil.formats.robomimic_export`) and
``autoil episodes import --format robomimic`` (:mod:`autoil.formats.robomimic_import`) read and
write robomimic's dataset layout (https://robomimic.github.io/docs/datasets/overview.html)::

    data/                          attrs: total (sum of num_samples), env_args (JSON, below)
      demo_<i>/                    attrs: num_samples, model_file (MJCF of the initial state)
        actions   (N, Da)          as recorded (autoil: float32)
        states    (N, S) float64   flat MuJoCo state [time, qpos, qvel] BEFORE each action
        rewards   (N,) float64     sparse: 1.0 at the last step iff the episode ended in success
        dones     (N,) int64       1 at the last step, else 0
        obs/<key> (N, ...)         the episode's observation keys; images (N,H,W,3) uint8, upright
    mask/<filter>                  (M,) bytes: demo names; ``human``, ``autonomous`` (and
                                   ``evaluation`` when any), robomimic's filter-key convention

``env_args`` follows robomimic's convention for robosuite envs (``EnvRobosuite.serialize``):
``{"env_name": task, "env_version": robosuite version, "type": 1, "env_kwargs": {robots,
controller_configs, control_freq, horizon, camera_names, camera_heights, camera_widths, ...}}``,
so ``robomimic.utils.env_utils.create_env_from_metadata`` rebuilds the env.

autoil additions (robomimic ignores unknown attrs): ``data`` attrs ``autoil_format``
(:data:`FORMAT`) and ``autoil_cell_config`` (the episodes' ``SimCellConfig`` as JSON); per demo
``autoil_episode_id``, ``source``, ``round``, ``policy_version``, ``operator_s``, ``seed`` (when
known), ``env_success`` (0/1, when known) and ``autoil_integration_state`` (the MuJoCo
integration state of the initial state, which makes replays of re-imported demos bit-exact).

Rewards: autoil records only the simulator's ground truth at the END of an episode
(``EpisodeMeta.env_success``), not per step, so the exported reward is 1.0 at the last step when
``env_success`` is true and 0 everywhere else (robomimic's own sparse rewards are 1 at every step
where the task holds; a success-at-the-end filter on ``rewards[-1]`` means the same in both).

Limits for robomimic tools: there is no ``next_obs`` group (robomimic's BC-family configs set
``hdf5_load_next_obs = False``; offline-RL algorithms such as BCQ/CQL/IQL need it: regenerate with
robomimic's ``dataset_states_to_obs.py``, which works from ``states`` + ``model_file``), no
``train``/``valid`` masks (robomimic's ``split_train_val.py`` adds them), and ``env_args`` holds
robosuite >= 1.5 composite controller configs (older robomimic/robosuite cannot build the env
from it, though they can still train from the arrays).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass
from typing import Any

import h5py
import numpy as np

from actors.sim.quiet import import_robosuite
from actors.sim.robosuite_cell import SimCellConfig
from actors.sim.robosuite_cell import _controller_config as _cell_controller_config
from bus.codec import ALLOWED_DTYPES
from bus.errors import InvalidId
from bus.keys import check_id

FORMAT = "autoil-robomimic/1"
ENV_TYPE_ROBOSUITE = 1
"""robomimic's ``EnvType.ROBOSUITE_TYPE``."""
_DEMO_RE = re.compile(r"demo_(\d+)")


class RobomimicFileError(ValueError):
    """A robomimic file that cannot be imported/exported: not HDF5, wrong layout, bad values."""


def demo_name(i: int) -> str:
    """robomimic's name of the i-th demonstration (``demo_0``, ``demo_1`` ...)."""
    return f"demo_{i}"


def sorted_demo_names(names: list[str]) -> list[str]:
    """``demo_<i>`` names in numeric order (robomimic's order); other names are an error."""
    bad = [n for n in names if not _DEMO_RE.fullmatch(n)]
    if bad:
        raise RobomimicFileError(f"data/ holds groups that are not demo_<i>: {sorted(bad)[:5]}")
    return sorted(names, key=lambda n: int(n[len("demo_") :]))


def controller_configs(config: SimCellConfig) -> dict[str, Any]:
    """The robosuite composite controller config the cell builds (imports robosuite, ~1 s).

    Taken from the cell's own (private) builder so the file describes exactly that controller.
    """
    return _cell_controller_config(config.robot, config.controller, config.action_space)


def env_args(config: SimCellConfig) -> dict[str, Any]:
    """robomimic's env metadata for episodes recorded in a cell built from ``config``."""
    height, width = config.camera_hw
    cameras = list(config.cameras)
    return {
        "env_name": config.task,
        "env_version": import_robosuite().__version__,
        "type": ENV_TYPE_ROBOSUITE,
        "env_kwargs": {
            "robots": [config.robot],
            "controller_configs": controller_configs(config),
            "control_freq": config.control_hz,
            "horizon": config.resolved_horizon,
            "ignore_done": True,
            "hard_reset": config.hard_reset,
            "reward_shaping": False,
            "has_renderer": False,
            "has_offscreen_renderer": bool(cameras),
            "use_camera_obs": bool(cameras),
            "use_object_obs": True,
            "camera_depths": False,
            "camera_names": cameras or ["agentview"],
            "camera_heights": height,
            "camera_widths": width,
        },
    }


def _arm_part(configs: Any) -> dict[str, Any] | None:
    """The arm part of robosuite >= 1.5 composite configs, or an older part config itself."""
    if not isinstance(configs, dict):
        return None
    parts = configs.get("body_parts")
    if isinstance(parts, dict):
        for where in (parts.get("right"), (parts.get("arms") or {}).get("right")):
            if isinstance(where, dict) and isinstance(where.get("type"), str):
                return where
        return None
    return configs if isinstance(configs.get("type"), str) else None


def _arm_controller(configs: Any) -> str | None:
    """The arm controller type in robosuite >= 1.5 composite configs or older part configs."""
    part = _arm_part(configs)
    return None if part is None else part["type"]


def _arm_action_space(configs: Any) -> str:
    """``absolute`` where the arm takes absolute targets (robosuite 1.5 ``input_type``, older
    robomimic files' ``control_delta = false``), else ``delta``."""
    part = _arm_part(configs) or {}
    if part.get("input_type") == "absolute" or part.get("control_delta") is False:
        return "absolute"
    return "delta"


def _first(value: Any, default: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return value[0] if value else default
    return default if value is None else value


def cell_config_from_env_args(meta: dict[str, Any], task: str | None = None) -> SimCellConfig:
    """A SimCellConfig from robomimic ``env_args`` (or robosuite's raw ``env``/``env_info``).

    ``task`` overrides ``env_name``. Cameras are taken only when ``use_camera_obs`` is true.
    Controller gains are not taken over: the cell builds autoil's default config of the named
    controller type (a file made with other gains replays differently). RobomimicFileError when
    ``meta`` is not an env description.
    """
    kwargs = meta.get("env_kwargs")
    if not isinstance(kwargs, dict):
        raise RobomimicFileError("env_args has no env_kwargs object")
    name = task or meta.get("env_name")
    if not isinstance(name, str) or not name:
        raise RobomimicFileError("env_args has no env_name (pass --task)")
    cameras = kwargs.get("camera_names") if kwargs.get("use_camera_obs") else []
    cameras = [cameras] if isinstance(cameras, str) else list(cameras or [])
    try:
        return SimCellConfig(
            task=name,
            robot=str(_first(kwargs.get("robots"), "Panda")),
            controller=_arm_controller(kwargs.get("controller_configs")) or "OSC_POSE",
            action_space=_arm_action_space(kwargs.get("controller_configs")),
            control_hz=float(kwargs.get("control_freq", 20.0)),
            horizon=None if kwargs.get("horizon") is None else int(kwargs["horizon"]),
            cameras=tuple(str(c) for c in cameras),
            camera_hw=(
                int(_first(kwargs.get("camera_heights"), 84)),
                int(_first(kwargs.get("camera_widths"), 84)),
            ),
            hard_reset=bool(kwargs.get("hard_reset", True)),
        )
    except (TypeError, ValueError) as exc:
        raise RobomimicFileError(f"env_args: {exc}") from exc


def same_cell(a: SimCellConfig, b: SimCellConfig) -> bool:
    """Whether two configs record the same kind of episode (seed and horizon may differ)."""
    strip = {"seed": 0, "horizon": None}
    return dataclasses.replace(a, **strip) == dataclasses.replace(b, **strip)


def parse_json_attr(value: Any, what: str) -> dict[str, Any]:
    """An HDF5 string attribute holding a JSON object; RobomimicFileError otherwise."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    try:
        out = json.loads(value)
    except (TypeError, ValueError) as exc:
        raise RobomimicFileError(f"{what} is not JSON: {exc}") from exc
    if not isinstance(out, dict):
        raise RobomimicFileError(f"{what} is not a JSON object")
    return out


# ---------------------------------------------------------------------------------------------
# reading and checking demos
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Demo:
    """One ``data/demo_<i>`` read from a file (N steps, Da action dims, S state dims)."""

    name: str
    actions: np.ndarray
    """(N, Da) float, as stored."""
    states: np.ndarray
    """(N, S) float64 flat MuJoCo states before each action."""
    obs: dict[str, np.ndarray] | None
    """key -> (N, ...) as stored; None when the demo has no ``obs`` group."""
    model_xml: str
    integration_state: np.ndarray | None
    operator_s: float
    origin_episode_id: str
    """``autoil_episode_id`` of files exported by autoil, else ""."""
    reward_success: bool | None
    """``rewards[-1] > 0``; None without rewards."""


def _text(value: Any) -> str:
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", errors="replace")
    return str(value)


def _dataset(group: h5py.Group, key: str, where: str, ndim: int, kinds: str) -> h5py.Dataset:
    obj = group.get(key)
    if not isinstance(obj, h5py.Dataset):
        raise RobomimicFileError(f"{where}: no dataset {key!r}")
    if obj.ndim != ndim or obj.dtype.kind not in kinds:
        raise RobomimicFileError(
            f"{where}/{key}: {obj.dtype}{obj.shape}, expected {ndim}-D of kind {kinds!r}"
        )
    return obj


def _storable(ds: h5py.Dataset, where: str) -> None:
    """The dtype can be written to an episode file (little-endian form in bus.codec's list)."""
    little = ds.dtype.newbyteorder("<") if ds.dtype.byteorder == ">" else ds.dtype
    if little.str not in ALLOWED_DTYPES:
        raise RobomimicFileError(f"{where}: dtype {ds.dtype} cannot be stored in an episode")


def _finite(ds: h5py.Dataset, where: str) -> None:
    if ds.dtype.kind == "f" and ds.size and not np.all(np.isfinite(ds[()])):
        raise RobomimicFileError(f"{where}: non-finite values")


def _check_obs(obs: Any, where: str, n: int) -> None:
    if not isinstance(obs, h5py.Group):
        raise RobomimicFileError(f"{where}: 'obs' is not a group")
    for key, ds in obs.items():
        try:
            check_id(key, "observation key")
        except InvalidId as exc:
            raise RobomimicFileError(f"{where}/obs: {exc}") from exc
        if not isinstance(ds, h5py.Dataset) or ds.ndim < 1 or ds.shape[0] != n:
            raise RobomimicFileError(f"{where}/obs/{key}: expected a dataset of {n} rows")
        _storable(ds, f"{where}/obs/{key}")
        _finite(ds, f"{where}/obs/{key}")


def check_demo(group: Any, name: str, need_obs: bool) -> int:
    """Check one demo's layout and values (all but uint8 images are read); returns N steps."""
    where = f"data/{name}"
    if not isinstance(group, h5py.Group):
        raise RobomimicFileError(f"{where} is not a group")
    actions = _dataset(group, "actions", where, 2, "f")
    states = _dataset(group, "states", where, 2, "f")
    n = actions.shape[0]
    if states.shape[0] != n:
        raise RobomimicFileError(f"{where}: {states.shape[0]} states for {n} actions")
    if "rewards" in group and _dataset(group, "rewards", where, 1, "fiub").shape[0] != n:
        raise RobomimicFileError(f"{where}: rewards do not have {n} rows")
    if "model_file" not in group.attrs:
        raise RobomimicFileError(f"{where}: no model_file attr (the initial state's model)")
    if "obs" in group:
        _check_obs(group["obs"], where, n)
    elif need_obs and n:
        raise RobomimicFileError(f"{where}: no obs, and --no-sim forbids re-deriving them")
    for key, ds in (("actions", actions), ("states", states)):
        _storable(ds, f"{where}/{key}")
        _finite(ds, f"{where}/{key}")
    operator_s = group.attrs.get("operator_s", 0.0)
    if not (np.isscalar(operator_s) and math.isfinite(float(operator_s)) and operator_s >= 0):
        raise RobomimicFileError(f"{where}: bad operator_s attr {operator_s!r}")
    integ = group.attrs.get("autoil_integration_state")
    if integ is not None and not (np.ndim(integ) == 1 and np.all(np.isfinite(integ))):
        raise RobomimicFileError(f"{where}: bad autoil_integration_state attr")
    return int(n)


def check_file(data: h5py.Group, names: list[str], need_obs: bool) -> dict[str, int]:
    """Check every demo (see :func:`check_demo`); name -> N. RobomimicFileError on the first
    problem; an empty ``data`` is one too."""
    if not names:
        raise RobomimicFileError("data holds no demo_<i> group")
    return {name: check_demo(data[name], name, need_obs) for name in names}


def read_demo(data: h5py.Group, name: str) -> Demo:
    """Read one checked demo into memory."""
    group = data[name]
    rewards = np.asarray(group["rewards"][()]) if "rewards" in group else None
    obs = {k: np.asarray(v[()]) for k, v in group["obs"].items()} if "obs" in group else None
    integ = group.attrs.get("autoil_integration_state")
    return Demo(
        name=name,
        actions=np.asarray(group["actions"][()]),
        states=np.asarray(group["states"][()], dtype=np.float64),
        obs=obs,
        model_xml=_text(group.attrs["model_file"]),
        integration_state=None if integ is None else np.asarray(integ, dtype=np.float64),
        operator_s=float(group.attrs.get("operator_s", 0.0)),
        origin_episode_id=_text(group.attrs.get("autoil_episode_id", "")),
        reward_success=None if rewards is None or not len(rewards) else bool(rewards[-1] > 0),
    )
