"""True (noise-free) state of a robosuite env for scripted demonstrators and reset skills."""

from __future__ import annotations

from typing import Any

import numpy as np


def _quat_xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]], dtype=np.float64)


def privileged(env: Any) -> dict[str, np.ndarray]:
    sim, robot = env.sim, env.robots[0]
    model, data = sim.model, sim.data
    eef_site = robot.eef_site_id["right"]
    out = {
        "eef_pos": np.array(data.site_xpos[eef_site], dtype=np.float64),
        "eef_quat": _quat_xyzw(_site_quat(model, data, eef_site)),
        "gripper_qpos": np.array(data.qpos[robot._ref_gripper_joint_pos_indexes["right"]]),
    }
    for obj in env.model.mujoco_objects:
        if obj.name.startswith("Visual"):
            continue
        bid = model.body_name2id(obj.root_body)
        out[f"{obj.name}_pos"] = np.array(data.body_xpos[bid])
        out[f"{obj.name}_quat"] = _quat_xyzw(data.body_xquat[bid])
        geoms = np.flatnonzero(model.geom_bodyid == bid)
        if len(geoms):
            out[f"{obj.name}_size"] = np.array(model.geom_size[geoms[0]])
        for sid in range(model.nsite):
            name = model.site_id2name(sid)
            if (
                name
                and name.startswith(f"{obj.name}_")
                and name.endswith("_site")
                and "default" not in name
            ):
                out[f"{name[:-5]}_pos"] = np.array(data.site_xpos[sid])
    for peg in ("peg1", "peg2"):
        if hasattr(env, f"{peg}_body_id"):
            bid = getattr(env, f"{peg}_body_id")
            out[f"{peg}_pos"] = np.array(data.body_xpos[bid])
            out[f"{peg}_size"] = np.array(
                model.geom_size[np.flatnonzero(model.geom_bodyid == bid)[0]]
            )
    if hasattr(env, "target_bin_placements") and getattr(env, "object_id", None) is not None:
        out["target_pos"] = np.array(env.target_bin_placements[env.object_id], dtype=np.float64)
    return out


def _site_quat(model: Any, data: Any, site_id: int) -> np.ndarray:
    import mujoco

    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(data.site_xmat[site_id], dtype=np.float64))
    return quat
