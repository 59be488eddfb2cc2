"""No visual meshes where nothing renders: a robosuite env without cameras compiles in a fraction.

The first MuJoCo compile of a process decodes every mesh file the model names. For robosuite's
Panda that is 37 MB of OBJ text for its visual meshes (render-only: ``contype="0"
conaffinity="0"``) against 0.7 MB of STL for its collision meshes; measured on a 2-vCPU machine,
the decode was ~2.4 of the 4.3 CPU-s that building a Lift env took. robosuite compiles the robot
on its own (``RobotModel.set_mujoco_model``: a model it keeps but never reads) and then the scene.

This module swaps the file of every *visual-only* mesh for a 4-vertex inline placeholder:

* in the robot-alone model always (robosuite never renders or reads it);
* in the scene only when the env has neither an on-screen nor an off-screen renderer, i.e. when
  nothing robosuite does can draw it (``use_camera_obs`` needs the off-screen one).

A mesh is visual-only when every geom that uses it says ``contype="0" conaffinity="0"`` and its
body states its ``<inertial>``, so the geom adds no mass and no contact. The compiled physics is
then the same: ``tests/actors/test_visual_meshes.py`` checks masses, inertias, collision geoms
and a 60-step trajectory bit for bit against the full model. The env's own XML
(``env.model.get_xml()``, what episodes and initial states record) is not changed; only the
string MuJoCo compiles is. ``AUTOIL_VISUAL_MESHES=keep`` turns the swap off.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from typing import Any

ENV = "AUTOIL_VISUAL_MESHES"
PLACEHOLDER = "0 0 0  0.01 0 0  0 0.01 0  0 0 0.01"
_installed = False
stats = {"scene_stripped": 0, "scene_kept": 0, "robot_stripped": 0}
"""This process's compiles (tests read them)."""


def enabled() -> bool:
    value = os.environ.get(ENV, "").lower()
    if value not in ("", "strip", "keep"):
        raise ValueError(f"{ENV}={value!r}: say 'keep' (full visual meshes) or leave it unset")
    return value != "keep"


def strip_visual_meshes(xml: str) -> str:
    """``xml`` with each visual-only mesh's file replaced by an inline placeholder."""
    root = ET.fromstring(xml)
    asset = root.find("asset")
    if asset is None:
        return xml
    compiler = root.find("compiler")
    if compiler is not None and compiler.get("inertiafromgeom") == "true":
        return xml  # every geom adds mass: none is visual-only
    users: dict[str, list[bool]] = {}
    for body in root.iter("body"):
        stated = body.find("inertial") is not None
        for geom in body.findall("geom"):
            if geom.get("mesh") is not None:
                visual = geom.get("contype") == "0" and geom.get("conaffinity") == "0"
                users.setdefault(geom.get("mesh", ""), []).append(visual and stated)
    for world in root.findall("worldbody"):  # a mesh geom of the world body: keep its mesh
        for geom in world.findall("geom"):
            if geom.get("mesh") is not None:
                users.setdefault(geom.get("mesh", ""), []).append(False)
    changed = 0
    for mesh in asset.findall("mesh"):
        name = mesh.get("name")
        if mesh.get("file") and name in users and all(users[name]):
            for attr in ("file", "scale", "refpos", "refquat"):
                mesh.attrib.pop(attr, None)
            mesh.set("vertex", PLACEHOLDER)
            changed += 1
    return ET.tostring(root, encoding="unicode") if changed else xml


def install() -> None:
    """Route robosuite's robot-alone and render-free scene compiles through the swap (once per
    process; robosuite must be importable)."""
    global _installed
    if _installed or not enabled():
        return
    import mujoco
    from robosuite.environments.base import MujocoEnv
    from robosuite.models.robots.robot_model import RobotModel

    original_get_model = RobotModel.get_model
    original_edit = MujocoEnv.edit_model_xml

    def get_model(self: Any, mode: str = "mujoco") -> Any:
        if mode != "mujoco":
            return original_get_model(self, mode)
        stats["robot_stripped"] += 1
        return mujoco.MjModel.from_xml_string(
            strip_visual_meshes(ET.tostring(self.root, encoding="unicode"))
        )

    def edit_model_xml(self: Any, xml_str: str) -> str:
        xml = original_edit(self, xml_str)
        if self.has_renderer or self.has_offscreen_renderer:
            stats["scene_kept"] += 1
            return xml
        stats["scene_stripped"] += 1
        return strip_visual_meshes(xml)

    RobotModel.get_model = get_model
    MujocoEnv.edit_model_xml = edit_model_xml
    _installed = True
