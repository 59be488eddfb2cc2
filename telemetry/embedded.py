"""What ``autoil run --telemetry`` adds to the processes it starts (for the recipe conductor).

The store, success, reset and learner services always publish their low-rate telemetry; actors
publish theirs (frames, pose, path, actions, outcomes) only with ``--telemetry``; and one
``autoil viewer`` process bridges it all into a Rerun recording whose id names the run::

    argv = ["actor", "--cell", cell, ...] + actor_args(telemetry)
    if telemetry:
        start("viewer", *viewer_args(endpoint, fleet, run_id, save=out / "telemetry.rrd"))

Start the viewer before the actors (it prints ``recording`` when it listens) and stop it last
with SIGTERM: it flushes the recording and exits 0.
"""

from __future__ import annotations

from pathlib import Path


def actor_args(enabled: bool) -> list[str]:
    """Extra ``autoil actor`` arguments: ``["--telemetry"]`` when telemetry is on."""
    return ["--telemetry"] if enabled else []


def viewer_args(
    endpoint: str,
    fleet: str,
    run_id: str,
    *,
    save: Path | str | None = None,
    spawn: bool = False,
    web: bool = False,
    connect_viewer: str | None = None,
) -> list[str]:
    """``autoil viewer`` arguments for run ``run_id`` of ``fleet`` (recording id
    ``FLEET-RUN_ID``), connecting to ``endpoint``; at least one output must be chosen."""
    args = ["viewer", "--connect", endpoint, "--fleet", fleet, "--run-id", run_id]
    if save is not None:
        args += ["--save", str(save)]
    if spawn:
        args.append("--spawn")
    if web:
        args.append("--web")
    if connect_viewer:
        args += ["--connect-viewer", connect_viewer]
    if len(args) == 7:
        raise ValueError("viewer_args: choose save, spawn, web or connect_viewer")
    return args
