"""Staged success (issue 18): the sub-goals of a task, read from the simulator at every step.

The study explains falling success rates by how far the policies get (e.g. NutAssemblySquare: the
nut grasped, moved near the peg, put on the peg). :func:`stage_flags` says which stages hold now;
the runner records the first step each was reached (``actors.runner.run_episode``), the episode
carries them in ``meta.extra["stages"]`` (:func:`format_stages`: ``"grasped=12,lifted=30"``,
empty when none was reached; absent for a task without stages or a cell without a simulator),
the store's rows repeat it (``EpisodeRow.stages``), and the recipe's report gives every evaluated
policy's rate per stage.

Stages, in task order (the last one is robosuite's own success check):

* Lift: ``grasped`` (both fingers on the cube: robosuite's ``_check_grasp``), ``lifted``
  (success: the cube 4 cm above the table);
* Stack: ``grasped`` (cube A), ``lifted`` (cube A 4 cm above the table), ``stacked`` (success);
* NutAssemblySquare: ``grasped`` (the square nut), ``near_peg`` (the nut within 5 cm of its peg
  in x and y, lifted: the approach), ``on_peg`` (success);
* PickPlaceCan (and the other PickPlace tasks with one object): ``grasped``, ``lifted`` (5 cm
  above where it rests on the floor of the bin it started in), ``placed`` (success: in its
  target bin).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

STAGES: dict[str, tuple[str, ...]] = {
    "Lift": ("grasped", "lifted"),
    "Stack": ("grasped", "lifted", "stacked"),
    "NutAssemblySquare": ("grasped", "near_peg", "on_peg"),
    "PickPlaceCan": ("grasped", "lifted", "placed"),
    "PickPlaceBread": ("grasped", "lifted", "placed"),
    "PickPlaceCereal": ("grasped", "lifted", "placed"),
    "PickPlaceMilk": ("grasped", "lifted", "placed"),
}
"""The stages of each task that has them, in the order a success passes them."""


def stages_of(task: str) -> tuple[str, ...]:
    """The stage names of ``task`` (empty: it has none)."""
    return STAGES.get(task, ())


def _height(env: Any, body_id: int) -> float:
    return float(env.sim.data.body_xpos[body_id][2])


def _grasped(env: Any, geoms: Any) -> bool:
    return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=geoms))


def stage_flags(task: str, env: Any) -> dict[str, bool]:
    """Which stages of ``task`` hold in robosuite ``env`` now ({} for a task without stages)."""
    if task not in STAGES:
        return {}
    success = bool(env._check_success())
    if task == "Lift":
        return {"grasped": _grasped(env, env.cube), "lifted": success}
    if task == "Stack":
        table = float(env.model.mujoco_arena.table_offset[2])
        lifted = _height(env, env.cubeA_body_id) > table + 0.04
        return {"grasped": _grasped(env, env.cubeA), "lifted": lifted, "stacked": success}
    if task == "NutAssemblySquare":
        nut = env.nuts[env.nut_id]
        pos = np.asarray(env.sim.data.body_xpos[env.obj_body_id[nut.name]])
        peg = np.asarray(env.sim.data.body_xpos[env.peg1_body_id])
        near = bool(np.all(np.abs(pos[:2] - peg[:2]) < 0.05)) and pos[2] > float(
            env.table_offset[2]
        )
        return {"grasped": _grasped(env, nut), "near_peg": near, "on_peg": success}
    obj = env.objects[env.object_id]  # PickPlace*: it rests with its bottom on bin1's floor
    rest = float(env.bin1_pos[2]) - float(obj.bottom_offset[2])
    lifted = _height(env, env.obj_body_id[obj.name]) > rest + 0.05
    return {"grasped": _grasped(env, obj), "lifted": lifted, "placed": success}


class StageTracker:
    """The first step (1-based) at which each stage of one episode held."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self.first: dict[str, int] = {}

    def update(self, step: int, flags: Mapping[str, bool]) -> None:
        for name in self.names:
            if flags.get(name) and name not in self.first:
                self.first[name] = step

    def text(self) -> str:
        """:func:`format_stages` of what this episode reached."""
        return format_stages(self.first, self.names)


def format_stages(first: Mapping[str, int], names: tuple[str, ...]) -> str:
    """``"grasped=12,lifted=30"``: the stages reached, in task order, with their first step."""
    return ",".join(f"{n}={first[n]}" for n in names if n in first)


def parse_stages(text: str) -> dict[str, int]:
    """Inverse of :func:`format_stages`; ValueError on anything else."""
    out: dict[str, int] = {}
    for part in filter(None, text.split(",")):
        name, sep, step = part.partition("=")
        if not sep or not name or not step.isdigit():
            raise ValueError(f"bad stages entry {part!r} (want name=step)")
        out[name] = int(step)
    return out


def stage_counts(entries: list[str | None], names: tuple[str, ...]) -> dict[str, int]:
    """How many of ``entries`` (each a :func:`format_stages` string, or None: not recorded)
    reached each stage of ``names``; ValueError when one was not recorded."""
    counts = dict.fromkeys(names, 0)
    for text in entries:
        if text is None:
            raise ValueError("an episode without recorded stages")
        for name in parse_stages(text):
            if name in counts:
                counts[name] += 1
    return counts
