"""autoil episodes <-> LeRobot dataset episodes, through a documented key map.

The key map (TOML, default ``autoil/formats/lerobot_keymap.toml``, shipped in the package;
``--keymap FILE``)::

    action = "action"                   # the actions' feature
    state = "observation.state"         # the concatenation of state_keys, in this order
    state_keys = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    image_prefix = "observation.images."  # obs "<cam>_image" <-> video "observation.images.<cam>"
    obs_prefix = "autoil.obs."          # every other array of the episode, unconcatenated
    [tasks]                             # autoil task -> LeRobot's natural-language task string
    Lift = "lift the cube"

A LeRobot policy reads ``observation.state``, ``observation.images.*`` and ``action``; the
``autoil.*`` features (each low-dim observation by its own name, the simulator states
``autoil.state``, the monotonic step times ``autoil.t_ns``, rewards ``autoil.reward``) make the trip
back exact and are not policy inputs (LeRobot types only ``observation.*`` and ``action``).
Per-episode columns (``meta/episodes``) carry the metadata, so filtering survives the trip:
``autoil/episode_id``, ``autoil/source``, ``autoil/round``, ``autoil/policy_version``,
``autoil/seed``, ``autoil/env_success``, ``autoil/label`` (newest tag), ``autoil/run_id``,
``autoil/cell``, ``autoil/operator_s``, and, for the exact round trip, ``autoil/meta`` (the
episode record), ``autoil/tags``, ``autoil/obs_spec`` (per-key dtype and step shape) and
``autoil/initial_state`` (base64 of the bus encoding).
"""

from __future__ import annotations

import base64
import json
import time
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from autoil.formats.lerobot_format import LeEpisode
from bus import codec
from bus.messages import EpisodeMeta, InitialState, StepBlock
from episodes.format import Episode
from episodes.meta_record import meta_from_record, meta_to_record

DEFAULT_KEYMAP = Path(str(resources.files("autoil.formats") / "lerobot_keymap.toml"))
"""The default key map: package data (pyproject.toml's package-data), so an installed wheel or the
container has it too, not only a checkout."""
IMAGE_SUFFIX = "_image"
T_NS, STATES, REWARD = "autoil.t_ns", "autoil.state", "autoil.reward"


@dataclass(frozen=True)
class KeyMap:
    action: str = "action"
    state: str = "observation.state"
    state_keys: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    image_prefix: str = "observation.images."
    obs_prefix: str = "autoil.obs."
    tasks: dict[str, str] = field(default_factory=dict)

    def task_text(self, task: str) -> str:
        return self.tasks.get(task, task)

    def task_of(self, text: str) -> str | None:
        """The autoil task whose text is ``text`` (None when the map has none)."""
        found = [t for t, s in self.tasks.items() if s == text]
        return found[0] if found else None


def load_keymap(path: str | Path | None = None) -> KeyMap:
    """The key map of ``path`` (default: DEFAULT_KEYMAP); ValueError naming a bad or unknown key."""
    path = Path(path) if path else DEFAULT_KEYMAP
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"key map {path}: {exc}") from exc
    known = set(KeyMap.__dataclass_fields__)
    if set(raw) - known:
        raise ValueError(
            f"key map {path}: unknown keys {sorted(set(raw) - known)} (known: {sorted(known)})"
        )
    if "state_keys" in raw:
        raw["state_keys"] = tuple(raw["state_keys"])
    km = KeyMap(**raw)
    for name in ("action", "state", "image_prefix", "obs_prefix"):
        if not isinstance(getattr(km, name), str) or not getattr(km, name):
            raise ValueError(f"key map {path}: {name} must be a non-empty string")
    return km


def _flat(arr: np.ndarray) -> np.ndarray:
    """(n, d), in a dtype a LeRobot feature can hold (float32/64, int64, bool); the original
    dtype and step shape travel in ``autoil/obs_spec``."""
    arr = np.asarray(arr)
    if arr.dtype.kind in "iu":
        arr = arr.astype(np.int64)
    elif arr.dtype.kind == "f" and arr.dtype.itemsize < 4:
        arr = arr.astype(np.float32)
    return arr.reshape(arr.shape[0], -1)


def to_lerobot(ep: Episode, km: KeyMap, tags: list[dict[str, Any]]) -> LeEpisode:
    """One autoil episode as a LeRobot episode (see the module doc)."""
    m, s = ep.meta, ep.steps
    missing = [k for k in km.state_keys if k not in s.obs]
    if missing:
        raise ValueError(
            f"{m.episode_id}: no observation {missing} for {km.state!r} (the key "
            f"map's state_keys); observations: {sorted(s.obs)}"
        )
    arrays = {
        km.action: np.asarray(s.actions, dtype=np.float32),
        km.state: np.concatenate(
            [_flat(s.obs[k]).astype(np.float32) for k in km.state_keys], axis=1
        ),
        T_NS: np.asarray(s.t_ns, dtype=np.int64)[:, None],
    }
    videos, spec = {}, {}
    for key, arr in sorted(s.obs.items()):
        spec[key] = [arr.dtype.str, list(arr.shape[1:])]
        if key.endswith(IMAGE_SUFFIX) and arr.ndim == 4 and arr.dtype == np.uint8:
            videos[km.image_prefix + key[: -len(IMAGE_SUFFIX)]] = np.asarray(arr)
        else:
            arrays[km.obs_prefix + key] = _flat(arr)
    if s.states is not None:
        arrays[STATES] = np.asarray(s.states, dtype=np.float64)
    if s.rewards is not None:
        arrays[REWARD] = np.asarray(s.rewards, dtype=np.float64).reshape(-1, 1)
    label = tags[-1]["label"] if tags else None
    init = (
        base64.b64encode(codec.encode(ep.initial_state)).decode("ascii")
        if ep.initial_state is not None
        else None
    )
    columns = {
        "autoil/episode_id": m.episode_id,
        "autoil/source": m.source,
        "autoil/round": m.round,
        "autoil/policy_version": m.policy_version,
        "autoil/seed": m.seed,
        "autoil/env_success": m.env_success,
        "autoil/label": label,
        "autoil/run_id": m.run_id,
        "autoil/cell": m.cell,
        "autoil/operator_s": float(m.operator_s),
        "autoil/meta": json.dumps(meta_to_record(m), sort_keys=True),
        "autoil/tags": json.dumps(tags, sort_keys=True),
        "autoil/obs_spec": json.dumps(spec),
        "autoil/initial_state": init,
    }
    return LeEpisode(task=km.task_text(m.task), arrays=arrays, videos=videos, columns=columns)


def dim_names(ep: Episode, km: KeyMap) -> dict[str, list[str]]:
    """Per-dimension names for info.json: the state's from its keys, actions' generic."""
    names = [f"{k}.{i}" for k in km.state_keys for i in range(_flat(ep.steps.obs[k]).shape[1])]
    return {km.state: names, km.action: [f"a{i}" for i in range(ep.steps.actions.shape[1])]}


@dataclass(frozen=True)
class Target:
    """What the imported episodes must fit: the cell's observation spec and action size (None:
    unchecked), and the identity the episodes get when the dataset does not carry autoil's."""

    task: str | None
    source: str = "human"
    cell: str = "lerobot-import"
    run_id: str = "lerobot-import"
    obs_spec: dict[str, tuple[tuple[int, ...], str]] | None = None
    action_dim: int | None = None


def _obs_from(le: LeEpisode, km: KeyMap, target: Target, n: int) -> dict[str, np.ndarray]:
    spec = json.loads(le.columns["autoil/obs_spec"]) if le.columns.get("autoil/obs_spec") else None
    obs: dict[str, np.ndarray] = {}
    for name, arr in le.videos.items():
        if name.startswith(km.image_prefix):
            obs[name[len(km.image_prefix) :] + IMAGE_SUFFIX] = np.ascontiguousarray(arr, np.uint8)
    for name, arr in le.arrays.items():
        if name.startswith(km.obs_prefix):
            obs[name[len(km.obs_prefix) :]] = arr
    if spec is None and km.state in le.arrays:  # a foreign dataset: split the state by the cell
        if target.obs_spec is None:
            raise ValueError(
                f"{km.state!r} can be split into {list(km.state_keys)} only against a "
                "cell (pass --task; --no-sim cannot tell the key sizes)"
            )
        sizes = [
            int(np.prod(target.obs_spec[k][0])) if k in target.obs_spec else -1
            for k in km.state_keys
        ]
        state = le.arrays[km.state]
        if -1 in sizes or sum(sizes) != state.shape[1]:
            raise ValueError(
                f"{km.state!r} has {state.shape[1]} dims; the cell's {list(km.state_keys)} have "
                f"{sizes} (-1: the cell has no such observation): edit the key map's state_keys"
            )
        for key, part in zip(km.state_keys, np.split(state, np.cumsum(sizes)[:-1], axis=1)):
            obs.setdefault(key, part)
    for key, arr in list(obs.items()):
        if spec is not None and key in spec:
            dtype, shape = spec[key]
            obs[key] = np.ascontiguousarray(arr, dtype=np.dtype(dtype)).reshape([n, *shape])
        elif target.obs_spec is not None and key in target.obs_spec:
            shape, dtype = target.obs_spec[key]
            obs[key] = np.ascontiguousarray(arr, dtype=np.dtype(dtype)).reshape([n, *shape])
    return obs


def check_fits(obs: dict[str, np.ndarray], actions: np.ndarray, target: Target, what: str) -> None:
    """ValueError naming every feature the target cell cannot use: actions of another size, an
    observation the cell does not make or makes in another shape. (Observations the cell makes
    and the dataset lacks are fine: a policy is trained on the keys it is configured with.)"""
    problems = []
    if target.action_dim is not None and actions.shape[1] != target.action_dim:
        problems.append(f"actions have {actions.shape[1]} dims, the cell takes {target.action_dim}")
    if target.obs_spec is not None:
        for key, arr in sorted(obs.items()):
            if key not in target.obs_spec:
                problems.append(f"the cell has no observation {key!r}")
            elif tuple(arr.shape[1:]) != tuple(target.obs_spec[key][0]):
                problems.append(
                    f"{key!r} has steps of {list(arr.shape[1:])}, the cell's "
                    f"{list(target.obs_spec[key][0])}"
                )
    if problems:
        raise ValueError(f"{what}: the target cell cannot use it: " + "; ".join(problems))


def from_lerobot(
    le: LeEpisode, km: KeyMap, target: Target, fps: int, index: int, new_id: str
) -> tuple[Episode, list[dict[str, Any]]]:
    """One LeRobot episode as an autoil episode and its tags (see the module doc)."""
    if km.action not in le.arrays:
        raise ValueError(f"episode {index}: no {km.action!r} feature (the key map's action)")
    actions = np.asarray(le.arrays[km.action], dtype=np.float64)
    n = actions.shape[0]
    obs = _obs_from(le, km, target, n)
    check_fits(obs, actions, target, f"episode {index}")
    t_ns = (
        le.arrays[T_NS][:, 0].astype(np.int64)
        if T_NS in le.arrays
        else np.round(np.arange(n) * (1e9 / fps)).astype(np.int64)
    )
    steps = StepBlock(
        t_ns=t_ns,
        actions=actions,
        obs=obs,
        states=le.arrays.get(STATES),
        rewards=le.arrays[REWARD][:, 0] if REWARD in le.arrays else None,
    )
    cols = le.columns
    if cols.get("autoil/meta"):
        meta = meta_from_record(json.loads(cols["autoil/meta"]))
    else:
        now = time.time_ns()
        task = target.task or km.task_of(le.task)
        if task is None:
            raise ValueError(
                f"episode {index}: task {le.task!r} is in neither the key map's "
                "[tasks] nor given (--task)"
            )
        meta = EpisodeMeta(
            episode_id=new_id,
            task=task,
            cell=target.cell,
            source=target.source,
            n_steps=n,
            run_id=target.run_id,
            control_hz=float(fps),
            started_unix_ns=now,
            ended_unix_ns=now,
            extra={"lerobot_episode_index": str(index)},
        )
    if target.task and meta.task != target.task:
        meta = replace(meta, task=target.task)
    init = cols.get("autoil/initial_state")
    initial = codec.decode(base64.b64decode(init), InitialState) if init else None
    tags = json.loads(cols["autoil/tags"]) if cols.get("autoil/tags") else []
    return Episode(meta=meta, steps=steps, initial_state=initial), tags
