"""Runs a grid's cells: ``autoil run`` processes, J at once, forks from shared snapshots.

``DIR`` holds ``experiment.json`` (the grid, its cells, their stage keys and the sharing
plan), ``grid.toml`` (a copy of the grid file), ``cells/cNNN.toml`` (each cell's config),
``cells/cNNN/`` (its run directory, as ``autoil run --out`` makes it), ``cells/cNNN.log`` (its
output) and ``shared/<key>/`` (the snapshots forks start from). A cell is done when its
``report.json`` exists; ``--resume`` runs the others (``autoil run --resume`` where a cell has
started, a fork or a fresh run where it has not). A cell whose process fails stops only the
cells that fork from a snapshot it has not left yet; the rest go on. Cells die with the
runner (kill -9 included: each gets SIGTERM, its services with it), so a crashed experiment
leaves no orphans and ``--resume`` continues it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from autoil.experiment.grid import Grid, dump_toml, plan
from autoil.recipe.procs import REPO, _die_with_parent
from autoil.recipe.procs import say as _say
from bus.errors import ConfigError

POLL_S = 1.0
PROGRESS_EVERY_S = 60.0
PROGRESS_FILE_S = 5.0
"""DIR/progress.json is rewritten on every change and at least this often (running stages)."""


def say(text: str) -> None:
    _say(text, "autoil experiment")


def progress_line(p: dict[str, Any]) -> str:
    """One line of a grid's progress (``progress.json``'s fields)."""
    eta = "after the first cell" if p.get("eta_s") is None else f"~{p['eta_s'] / 60:.0f} min"
    now = ", ".join(f"{k} {v}" for k, v in p["running"].items())
    so_far = f"{p['elapsed_s'] / 60:.0f} min so far, " if "elapsed_s" in p else ""
    return (
        f"grid {p['name']}: {len(p['done'])}/{p['cells']} done, {len(p['running'])} running"
        f"{f' ({now})' if now else ''}, {len(p['queued'])} queued, {len(p['failed'])} "
        f"failed; {so_far}ETA {eta}"
    )


class GridRunner:
    def __init__(
        self,
        grid: Grid,
        out: Path,
        *,
        resume: bool = False,
        jobs: int = 1,
        connect: tuple[str, ...] = (),
        layout: str = "local",
    ):
        """``layout``: ``local`` (cells run here, DIR/cells/cNNN) or ``k8s`` (an Indexed Job
        runs them, DIR/cells/k<i>: autoil.experiment.k8s); recorded in experiment.json."""
        if jobs < 1:
            raise ConfigError("--jobs must be >= 1")
        self.grid, self.out, self.jobs, self.connect = grid, Path(out).resolve(), jobs, connect
        self.layout = layout
        self.sharing = not connect
        """Stages are shared by copying run directories, which holds the episodes only where the
        store is the run's own (embedded); with --connect every cell runs all its stages."""
        self.forks, self.snaps = plan(grid.cells) if self.sharing else ({}, {})
        manifest = self.out / "experiment.json"
        if manifest.exists():
            if not resume:
                raise ConfigError(
                    f"{self.out} already holds an experiment: pass --resume to "
                    "continue it, or choose another --out"
                )
            old = json.loads(manifest.read_text())
            if old.get("grid_hash") != grid.hash():
                raise ConfigError(
                    f"{grid.path} differs from the grid this experiment started "
                    "with; resume with the same file, or start a new --out"
                )
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "cells").mkdir(exist_ok=True)
        (self.out / "grid.toml").write_text(grid.text)
        for cell in grid.cells:
            (self.out / "cells" / f"{cell.id}.toml").write_text(
                f"# cell {cell.id} of grid {grid.name} ({grid.path.name}): {grid.base.name} with "
                f"[set] and {cell.label()}; written by autoil experiment\n" + dump_toml(cell.data)
            )
        tmp = manifest.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.manifest(), indent=1, sort_keys=True))
        os.replace(tmp, manifest)

    def manifest(self) -> dict[str, Any]:
        g = self.grid
        return {
            "name": g.name,
            "grid": str(g.path),
            "base": str(g.base),
            "grid_hash": g.hash(),
            "axes": g.axes,
            "axis_order": list(g.axes),
            "baseline": g.baseline,
            "sharing": self.sharing,
            "layout": self.layout,
            "connect": list(self.connect),
            "cells": [
                {
                    "id": c.id,
                    "index": c.index,
                    "axes": c.axes,
                    "keys": c.keys,
                    "fork": vars(self.forks[c.index]) if c.index in self.forks else None,
                    "snapshots": self.snaps.get(c.index, {}),
                }
                for c in g.cells
            ],
        }

    # -- one cell ------------------------------------------------------------------------------
    def run_dir(self, i: int) -> Path:
        return self.out / "cells" / self.grid.cells[i].id

    def snapshot_dir(self, key: str) -> Path:
        return self.out / "shared" / key

    def done(self, i: int) -> bool:
        return (self.run_dir(i) / "report.json").exists()

    def ready(self, i: int) -> bool:
        fork = self.forks.get(i)
        started = (self.run_dir(i) / "state.json").exists()
        return started or fork is None or self.snapshot_dir(fork.key).exists()

    def command(self, i: int) -> list[str]:
        cell, run = self.grid.cells[i], self.run_dir(i)
        cmd = [
            sys.executable,
            "-m",
            "autoil.cli",
            "run",
            str(self.out / "cells" / f"{cell.id}.toml"),
            "--out",
            str(run),
        ]
        fork = self.forks.get(i)
        if (run / "state.json").exists():
            cmd.append("--resume")
        elif fork is not None:
            cmd += ["--fork-from", str(self.snapshot_dir(fork.key))]
        for stage, key in self.snaps.get(i, {}).items():
            cmd += ["--snapshot-after", f"{stage}={self.snapshot_dir(key)}"]
        for ep in self.connect:
            cmd += ["--connect", ep]
        return cmd

    def stage_of(self, i: int) -> str:
        """The stage a running cell is in (the last 'stage X: started' of its log)."""
        try:
            with open(self.out / "cells" / f"{self.grid.cells[i].id}.log", "rb") as f:
                f.seek(0, 2)
                f.seek(max(0, f.tell() - 8192))
                tail = f.read().decode(errors="replace").splitlines()
        except OSError:
            return "starting"
        for line in reversed(tail):
            if "stage " in line and line.endswith(": started"):
                return line.rsplit("stage ", 1)[-1].split(":")[0]
        return "starting"

    # -- the grid ------------------------------------------------------------------------------
    def run(self) -> list[int]:
        """Run every cell not done; the indices of the cells that failed (or could not start
        because a cell they fork from failed)."""
        n = len(self.grid.cells)
        queued = [i for i in range(n) if not self.done(i)]
        say(
            f"grid {self.grid.name}: {n} cells, {n - len(queued)} done, {len(queued)} to run, "
            f"{self.jobs} at a time; sharing {'on' if self.sharing else 'off (--connect)'}; "
            f"out {self.out}"
        )
        running: dict[int, tuple[subprocess.Popen, float]] = {}
        failed: list[int] = []
        walls: list[float] = []
        t0, last, written = time.monotonic(), 0.0, 0.0
        try:
            while queued or running:
                for i, (proc, started) in list(running.items()):
                    if proc.poll() is None:
                        continue
                    del running[i]
                    if proc.returncode == 0 and self.done(i):
                        walls.append(time.monotonic() - started)
                        say(
                            f"cell {self.grid.cells[i].id} ({self.grid.cells[i].label()}) done "
                            f"in {walls[-1]:.0f} s"
                        )
                    else:
                        failed.append(i)
                        say(
                            f"cell {self.grid.cells[i].id} FAILED (exit {proc.returncode}); "
                            f"its log: {self.out / 'cells' / (self.grid.cells[i].id + '.log')}"
                        )
                    last = 0.0
                for i in [i for i in queued if self.blocked(i, failed)]:
                    queued.remove(i)
                    failed.append(i)
                    say(
                        f"cell {self.grid.cells[i].id} cannot start: cell "
                        f"c{self.forks[i].source:03d}, whose snapshot it forks from, failed"
                    )
                for i in [i for i in queued if self.ready(i)][: self.jobs - len(running)]:
                    queued.remove(i)
                    fork = self.forks.get(i)
                    forking = fork is not None and not (self.run_dir(i) / "state.json").exists()
                    log = open(self.out / "cells" / f"{self.grid.cells[i].id}.log", "ab")
                    env = dict(os.environ, PYTHONUNBUFFERED="1")
                    env["PYTHONPATH"] = os.pathsep.join(
                        filter(None, [str(REPO), env.get("PYTHONPATH")])
                    )
                    running[i] = (
                        subprocess.Popen(
                            self.command(i),
                            stdout=log,
                            stderr=subprocess.STDOUT,
                            env=env,
                            preexec_fn=_die_with_parent(signal.SIGTERM),
                        ),
                        time.monotonic(),
                    )
                    log.close()
                    say(
                        f"cell {self.grid.cells[i].id} ({self.grid.cells[i].label()}) started"
                        + (
                            f", forked after {fork.stage} of c{fork.source:03d}"
                            if forking and fork
                            else ""
                        )
                    )
                    last = 0.0
                if queued and not running and not any(self.ready(i) for i in queued):
                    f = self.forks[queued[0]]
                    raise RuntimeError(
                        f"cell {self.grid.cells[queued[0]].id} waits for the snapshot "
                        f"{self.snapshot_dir(f.key)} of cell c{f.source:03d} after {f.stage}, "
                        f"which finished without it (was shared/ deleted?); remove "
                        f"{self.run_dir(f.source)} and run again with --resume to redo that cell"
                    )
                now = time.monotonic()
                if last == 0.0 or now - written >= PROGRESS_FILE_S:  # a change, or a while since
                    self.write_progress(queued, running, failed, walls)
                    written = now
                if now - last >= PROGRESS_EVERY_S:
                    self.progress(queued, running, failed, walls, now - t0)
                    last = now
                time.sleep(POLL_S)
            self.write_progress(queued, running, failed, walls)
        except KeyboardInterrupt:
            self.stop(running)
            raise
        return failed

    def blocked(self, i: int, failed: list[int]) -> bool:
        fork = self.forks.get(i)
        return fork is not None and fork.source in failed and not self.ready(i)

    def eta_s(self, left: int, walls: list[float]) -> float | None:
        """Seconds until the grid is done, from the mean wall of the cells finished so far."""
        if not walls:
            return None
        return sum(walls) / len(walls) * left / max(1, min(self.jobs, left))

    def progress(
        self,
        queued: list[int],
        running: dict,
        failed: list[int],
        walls: list[float],
        elapsed: float,
    ) -> None:
        say(
            progress_line(
                {**self.snapshot_of(queued, running, failed, walls), "elapsed_s": elapsed}
            )
        )

    def snapshot_of(
        self, queued: list[int], running: dict, failed: list[int], walls: list[float]
    ) -> dict[str, Any]:
        ids = [c.id for c in self.grid.cells]
        return {
            "name": self.grid.name,
            "cells": len(ids),
            "pid": os.getpid(),
            "done": [ids[i] for i in range(len(ids)) if self.done(i)],
            "running": {ids[i]: self.stage_of(i) for i in running},
            "queued": [ids[i] for i in queued],
            "failed": [ids[i] for i in failed],
            "eta_s": self.eta_s(len(queued) + len(running), walls),
            "updated_unix": time.time(),
        }

    def write_progress(
        self, queued: list[int], running: dict, failed: list[int], walls: list[float]
    ) -> None:
        """``DIR/progress.json`` (``autoil status --experiment DIR`` shows it)."""
        tmp = self.out / ".progress.tmp"
        tmp.write_text(json.dumps(self.snapshot_of(queued, running, failed, walls)))
        os.replace(tmp, self.out / "progress.json")

    def stop(self, running: dict) -> None:
        """Ctrl-C: every running cell gets SIGINT (its services stop; --resume continues)."""
        for proc, _ in running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 60.0
        for proc, _ in running.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
