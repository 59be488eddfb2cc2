"""Scripted demonstrators (privileged-state waypoint machines) standing in for human operators."""

from __future__ import annotations

from actors.demonstrators.base import DemoConfig, Demonstrator, DemoRollout, run_demo_episode


def make_demonstrator(task: str, config: DemoConfig) -> Demonstrator:
    """A fresh demonstrator for robosuite env ``task``; raises KeyError for unscripted tasks."""
    if task == "Lift":
        from actors.demonstrators.lift import LiftDemonstrator

        return LiftDemonstrator(config)
    if task == "NutAssemblySquare":
        from actors.demonstrators.square import SquareDemonstrator

        return SquareDemonstrator(config)
    if task == "Stack":
        from actors.demonstrators.stack import StackDemonstrator

        return StackDemonstrator(config)
    if task == "PickPlaceCan":
        from actors.demonstrators.can import CanDemonstrator

        return CanDemonstrator(config)
    raise KeyError(f"no scripted demonstrator for task {task!r}")


__all__ = ["DemoConfig", "Demonstrator", "DemoRollout", "make_demonstrator", "run_demo_episode"]
