"""The default Rerun blueprint of a fleet: one column per cell, plots and logs on the right.

Cells (left, a grid): every camera, the end-effector pose, live trail and last episode's path
in 3D, the actions, and the cell's events (policy version, episodes, reset plans and results,
cell status). Right: success rates, each learner's training curves, the store, and the fleet's
events (tags, drift alarms, operator requests, learner state).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import rerun.blueprint as rrb


@dataclass
class FleetLayout:
    """What the bridge has seen so far (the blueprint is rebuilt when this changes)."""

    cells: dict[str, set[str]] = field(default_factory=dict)
    """cell -> camera names."""
    success: set[str] = field(default_factory=set)
    learners: set[str] = field(default_factory=set)
    stores: set[str] = field(default_factory=set)
    resets: set[str] = field(default_factory=set)

    def key(self) -> tuple:
        return (
            tuple(sorted((c, tuple(sorted(v))) for c, v in self.cells.items())),
            tuple(sorted(self.success)),
            tuple(sorted(self.learners)),
            tuple(sorted(self.stores)),
            tuple(sorted(self.resets)),
        )


def _cell_column(cell: str, cameras: set[str]) -> rrb.Vertical:
    root = f"/telemetry/{cell}"
    views: list = [
        rrb.Spatial2DView(origin=f"{root}/camera/{cam}", name=f"{cell} {cam}")
        for cam in sorted(cameras)
    ]
    views.append(
        rrb.Spatial3DView(
            origin=root,
            name=f"{cell} end effector",
            contents=[f"+ {root}/step/**", f"+ {root}/episode/eef_path"],
        )
    )
    views.append(rrb.TimeSeriesView(origin=f"{root}/step/action", name=f"{cell} actions"))
    views.append(
        rrb.TextLogView(
            origin="/", name=f"{cell} events", contents=[f"+ {root}/**", f"+ /reset/{cell}/**"]
        )
    )
    return rrb.Vertical(*views, name=cell)


def fleet_blueprint(layout: FleetLayout) -> rrb.Blueprint:
    """The blueprint for what ``layout`` holds (cells, services)."""
    cells = [_cell_column(c, cams) for c, cams in sorted(layout.cells.items())]
    right: list = [
        rrb.TimeSeriesView(origin=f"/telemetry/{s}/success_rates", name=f"success rates ({s})")
        for s in sorted(layout.success)
    ]
    for name in sorted(layout.learners):
        right.append(
            rrb.TimeSeriesView(origin=f"/telemetry/{name}/train/losses", name=f"{name} loss")
        )
        right.append(
            rrb.TimeSeriesView(
                origin=f"/telemetry/{name}/train",
                name=f"{name} lr, samples/s",
                contents=[f"+ /telemetry/{name}/train/**", f"- /telemetry/{name}/train/losses/**"],
            )
        )
    right += [
        rrb.TimeSeriesView(origin=f"/telemetry/{s}/store", name=f"store {s}")
        for s in sorted(layout.stores)
    ]
    services = sorted(layout.success | layout.learners | layout.resets)
    right.append(
        rrb.TextLogView(
            origin="/telemetry",
            name="fleet events",
            contents=[f"+ /telemetry/{s}/**" for s in services] or "$origin/**",
        )
    )
    left = rrb.Grid(*cells, name="cells") if cells else rrb.TextLogView(origin="/", name="events")
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right, name="fleet"), column_shares=[3, 2]),
        collapse_panels=False,
    )
