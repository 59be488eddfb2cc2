"""A rollout stage on the run's own cells (``[recipe] cells = "local"``, ``make run``'s): cell k
an ``autoil actor`` subprocess for its block of seeds, a reset service for the stage when the
recipe follows resets; the conductor waits for every cell to finish."""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Callable
from typing import Any

from autoil.recipe.config import RecipeError, batch_reset_seed0
from autoil.recipe.procs import say
from bus.errors import BusError


def run_stage(
    c: Any,
    stage: str,
    rnd: int,
    policy: str,
    counts: list[int],
    progress: Callable[[], str],
    *,
    source: str,
    seeds: list[int],
    version: str = "",
    version_round: int = -1,
    resets: bool = False,
    horizon: int = 0,
    success_rule: str = "",
    batch: int = 0,
    variant: str = "",
    collection: str = "",
    explicit_ids: tuple[str, ...] = (),
    by_operator: bool = False,
) -> None:
    """``Conductor.run_cells`` on local cells (its docstring says what each argument means)."""
    from actors.sim.variants import parse_variant

    var = parse_variant(variant)
    mass = {k: v for k, v in var.items() if k != "object_xy_scale"}
    cell_variant = variant if not resets else ",".join(f"{k}={v:g}" for k, v in mass.items())
    if policy == "learned" and version_round < 0:
        raise ValueError("run_cells: a learned policy needs version_round")
    stage_dir = c.out / "stages" / stage
    stage_dir.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    if resets:
        # fresh rho_0 seeds per stage and attempt (config.seed_ranges owns the layout)
        counter = stage_dir / f"attempts-batch-{batch}"
        attempt = int(counter.read_text()) if counter.exists() else 0
        counter.write_text(str(attempt + 1))
        seed0 = batch_reset_seed0(rnd, stage.startswith("human"), batch, attempt)
        extra = []
        if "object_xy_scale" in var:  # rho'_0 for every draw
            extra += [
                "--set",
                f"reset.variant_scale={var['object_xy_scale']}",
                "--set",
                "reset.variant_fraction=1.0",
            ]
        if explicit_ids:  # only these initial states (failure-guided collection)
            ids = ",".join(f'"{x}"' for x in explicit_ids)
            extra += [
                "--set",
                f"reset.explicit_episode_ids=[{ids}]",
                "--set",
                "reset.explicit_fraction=1.0",
                "--set",
                f"reset.explicit_by_operator={str(by_operator).lower()}",
                "--set",
                f"reset.explicit_near_radius_m={c.recipe.guided_radius_m!r}",
            ]
        c.procs.start(
            f"reset-{stage}",
            "reset",
            *c.bus_flags("reset"),
            "--config",
            str(c.config_path),
            "--accounting",
            str(stage_dir / "reset_accounting.json"),
            "--set",
            f"reset.seed0={seed0}",
            "--set",
            f'reset.task="{c.recipe.task}"',
            *extra,
            wait_for="serving",
        )
        names.append(f"reset-{stage}")
    cells = []
    for k, n in enumerate(counts):
        if n <= 0:
            continue
        name = f"{stage}-cell-{k}"
        args = [
            "actor",
            "--cell",
            f"cell-{k}",
            "--env",
            c.recipe.task,
            "--policy",
            policy,
            "--episodes",
            str(n),
            "--seed",
            str(seeds[k]),
            "--config",
            str(c.config_path),
            "--spool",
            str(c.out / "spool" / f"cell-{k}"),
            "--set",
            f'actor.run_id="{c.state.run_id}"',
            "--set",
            f"actor.round={rnd}",
            "--set",
            f'actor.source="{source}"',
            "--set",
            f"actor.quality={c.recipe.demo_quality}",
            *c.bus_flags("actor", f"cell-{k}"),
        ]
        if horizon:
            args += ["--set", f"actor.horizon={horizon}"]
        if success_rule:
            args += ["--set", f'actor.success_rule="{success_rule}"']
        if cell_variant:
            args += ["--set", f'actor.variant="{cell_variant}"']
        if collection:
            args += ["--set", f'actor.collection="{collection}"']
        if policy == "learned":
            args += [
                "--checkpoint-policy",
                c.policy_of(version_round),
                "--checkpoint-version",
                version,
            ]
            if c.public_key is not None:
                args += ["--set", f'actor.checkpoint_public_key="{c.public_key}"']
        if resets:
            args += ["--follow-resets", "--reset-fail-prob", str(c.recipe.reset_fail_prob)]
        if c.telemetry:
            args += ["--telemetry"]
        c.procs.start(name, *args, death_signal=signal.SIGKILL)
        cells.append(name)
    deadline = time.monotonic() + c.recipe.stage_timeout_s
    last = 0.0
    try:
        while any(c.procs.running[cell].poll() is None for cell in cells):
            c.procs.check(c.services + names)
            if time.monotonic() > deadline:
                raise RecipeError(
                    f"stage {stage} ran past recipe.stage_timeout_s; logs in {c.procs.logs}"
                )
            if time.monotonic() - last > 10:
                last = time.monotonic()
                with contextlib.suppress(BusError):
                    say(f"  {stage}: {progress()}")
            time.sleep(0.5)
        for cell in cells:
            code = c.procs.stop(cell)
            if code != 0:
                raise c.procs.failure(cell, code)
    finally:
        for cell in cells:
            c.procs.stop(cell)
        for n in names:
            c.procs.stop(n)
