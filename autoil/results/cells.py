"""The report's "Cells" section: which cell, host and CPU ran the run's episodes (local cells, or
the fleet's: ``[recipe] cells = "fleet"``)."""

from __future__ import annotations

from typing import Any


def cells_of(c: Any) -> dict[str, Any]:
    """Which cells ran the run's episodes: {mode, by_cell: {cell: {episodes, host, cpu}},
    by_stage: {stage: {cell: trials}}, reissued, duplicates}. A fleet run's hosts and CPUs come
    from the cells' offers (per-trial outcomes reproduce bitwise on one CPU kind only); a local
    run's cells all ran on this host."""
    import platform

    from actors.join import cpu_model

    st = c.state.stages
    by_cell: dict[str, dict[str, Any]] = {}
    for x in c.rows(collection=None):
        row = by_cell.setdefault(x.cell, {"episodes": 0, "host": "", "cpu": ""})
        row["episodes"] += 1
    by_stage: dict[str, dict[str, int]] = {}
    reissued = duplicates = 0
    for rec in st.values():
        for name, placed in (rec.get("placement") or {}).items():
            by_stage[name] = {k: v["trials"] for k, v in placed["cells"].items()}
            reissued += placed["reissued"]
            duplicates += len(placed["duplicates"])
            for k, v in placed["cells"].items():
                if k in by_cell:
                    by_cell[k].update(host=v["host"], cpu=v["cpu"])
    if c.recipe.cells == "local":
        for row in by_cell.values():
            row.update(host=platform.node(), cpu=cpu_model())
    return {
        "mode": c.recipe.cells,
        "by_cell": dict(sorted(by_cell.items())),
        "by_stage": by_stage,
        "reissued": reissued,
        "duplicates": duplicates,
    }


def cells_lines(rep: dict[str, Any]) -> list[str]:
    cells = rep.get("cells")
    if not cells or not cells["by_cell"]:
        return []
    lines = [
        "## Cells",
        "",
        f"Rollouts ran on {'the fleet' if cells['mode'] == 'fleet' else 'local'} cells"
        + (
            f"; {cells['reissued']} trials ran again after a lost lease, {cells['duplicates']} "
            "duplicate episodes kept in the store and not counted"
            if cells["mode"] == "fleet"
            else ""
        )
        + ". Per-trial outcomes reproduce bitwise on one CPU kind; across CPU kinds in "
        "distribution only.",
        "",
        "| cell | episodes | host | CPU |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {k} | {v['episodes']} | {v['host']} | {v['cpu']} |" for k, v in cells["by_cell"].items()
    ]
    return [*lines, ""]
