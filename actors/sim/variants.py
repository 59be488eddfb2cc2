"""Out-of-distribution variants of a simulated cell's initial distribution, named by one string.

A variant spec is ``key=value[,key=value]`` with the keys

* ``object_xy_scale`` (> 1): rho'_0, every object's start drawn over the ring between its
  placement box and that box scaled by the value about the placement centre (uniform over the
  ring's area, none inside rho_0's box: ``actors.sim.reset_skills.ring_offset``; 2 puts objects
  up to twice as far out);
  the reset service's ``object_xy_scale`` variant for cells that follow resets;
* ``object_mass_scale`` (> 0): a different object, the task's own with its mass (and inertia)
  scaled by the value (``SimCellConfig.object_mass_scale``; robosuite builds Lift's cube from a
  density, so a heavier cube is "another mass of the task's object").

``""`` is rho_0 itself. Used by ``actor.variant``, ``recipe.eval_variants`` (evaluation in and out
of distribution) and ``recipe.collect_variant`` (autonomous data from the variant).
"""

from __future__ import annotations

import math

KEYS = ("object_xy_scale", "object_mass_scale")


def parse_variant(spec: str) -> dict[str, float]:
    """{key: value} of a spec; ValueError naming what is wrong."""
    out: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        key, eq, value = part.partition("=")
        key = key.strip()
        if not eq or key not in KEYS:
            raise ValueError(
                f"variant {spec!r}: {part!r} is not KEY=VALUE with KEY one of {', '.join(KEYS)}"
            )
        if key in out:
            raise ValueError(f"variant {spec!r}: {key} given twice")
        try:
            x = float(value)
        except ValueError:
            raise ValueError(f"variant {spec!r}: {key} = {value!r} is not a number") from None
        if not (math.isfinite(x) and x > 0):
            raise ValueError(f"variant {spec!r}: {key} must be a positive number, got {value}")
        if key == "object_xy_scale" and not x > 1:
            raise ValueError(
                f"variant {spec!r}: object_xy_scale must be > 1 (starts in the ring between "
                f"rho_0's placement box and that box scaled), got {value}"
            )
        out[key] = x
    return out


def variant_name(spec: str) -> str:
    """An id-safe name of a spec (``object_xy_scale-2``; several joined by ``-and-``; ``rho0``):
    a stage, a log file and an episode's collection label are named by it."""
    v = parse_variant(spec)
    return "-and-".join(f"{k}-{v[k]:g}".replace("+", "") for k in KEYS if k in v) or "rho0"
