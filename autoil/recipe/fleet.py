"""A rollout stage on the fleet (``[recipe] cells = "fleet"``): the stage's trials, the rule for
which cell may run them, and the wait until each has committed once.

The trials are the seeds the run's ``recipe.actors`` local cells would run (cell k's block
``seeds[k] .. seeds[k] + counts[k] - 1``), so a local and a fleet run of one config run the same
trials; the cells that join run them in whatever order and placement the leases give.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

from autoil.recipe.config import RecipeError
from autoil.recipe.procs import say
from bus.errors import BusError
from bus.messages import CellOffer, Trial

NO_CELLS_HINT_S = 30.0
"""How often a stage without any cell repeats how to add one."""


def trial_seeds(counts: list[int], seeds: list[int]) -> list[int]:
    """The seeds of a stage: cell k's block of ``counts[k]`` from ``seeds[k]``, in order."""
    return [seeds[k] + j for k, n in enumerate(counts) for j in range(max(0, n))]


def why_not(c: Any, rnd: int) -> Callable[[CellOffer, Trial], str]:
    """The rule for the stages of round ``rnd``: why a cell cannot run one of their trials."""
    from actors.actor import ActorConfig
    from bus import config as cfglib

    actor = cfglib.load(ActorConfig, c.data, "actor")
    task, space = c.recipe.task, actor.action_space
    cameras = tuple(sorted(actor.cameras))
    needs = tuple(c.experiment_of(rnd).policy.input_keys)

    def check(o: CellOffer, t: Trial) -> str:
        if o.task != task:
            return f"it runs task {o.task}, the recipe {task}"
        if o.action_space != space:
            return f"it takes {o.action_space} actions, the recipe's cells {space} ones"
        if t.policy not in o.policies:
            return f"it cannot run a {t.policy} policy (it runs {', '.join(o.policies)})"
        if tuple(sorted(o.cameras)) != cameras:
            return (
                f"it renders cameras {', '.join(o.cameras) or 'none'}, the recipe's cells "
                f"{', '.join(cameras) or 'none'} ([actor] cameras)"
            )
        if cameras and tuple(o.image_hw) != tuple(actor.image_hw):
            return f"its images are {o.image_hw}, the recipe's {actor.image_hw}"
        if t.horizon > o.horizon:
            return f"it runs {o.horizon} steps per episode at most, the trials {t.horizon}"
        if t.variant != o.variant:
            return (
                f"it was built with variant {o.variant or 'rho_0'!r}, the stage needs "
                f"{t.variant or 'rho_0'!r} (start a cell with [actor] variant)"
            )
        if t.policy == "learned":
            missing = sorted(set(needs) - set(o.obs_keys))
            if missing:
                return f"it lacks the observation keys {', '.join(missing)} the policy reads"
        return ""

    return check


def run_stage(
    c: Any,
    stage: str,
    rnd: int,
    policy: str,
    counts: list[int],
    seeds: list[int],
    progress: Callable[[], str],
    *,
    source: str,
    version: str = "",
    version_round: int = -1,
    horizon: int = 0,
    success_rule: str = "",
    variant: str = "",
    collection: str = "",
) -> dict[str, Any]:
    """Lease the stage's trials to the fleet's cells and wait until each has committed once;
    returns the placement record ({cells: {cell: trials, host, cpu}, reissued, duplicates})."""
    from actors.actor import ActorConfig
    from actors.sim.robosuite_cell import default_horizon
    from bus import config as cfglib
    from episodes.trials import split_duplicates

    actor = cfglib.load(ActorConfig, c.data, "actor")
    learned = policy == "learned"
    if learned and version_round < 0:
        raise ValueError("run_stage: a learned policy needs version_round")
    steps = horizon or actor.horizon or default_horizon(c.recipe.task)
    trials = [
        Trial(
            trial_id=f"{stage}-{seed}",
            run_id=c.state.run_id,
            stage=stage,
            seed=seed,
            policy="learned" if learned else "scripted",
            source=source,
            round=rnd,
            checkpoint_policy=c.policy_of(version_round) if learned else "",
            version=version if learned else "",
            collection=collection,
            horizon=steps,
            success_rule=success_rule or actor.success_rule,
            n_action_steps=actor.n_action_steps,
            variant=variant,
            quality=c.recipe.demo_quality,
            lease_s=c.recipe.lease_s,
        )
        for seed in trial_seeds(counts, seeds)
    ]
    ids = {t.trial_id for t in trials}
    query: dict[str, Any] = {"source": source}
    if source == "evaluation":
        query["policy_version"] = version
    else:
        query["round"] = rnd
    duplicates: list[Any] = []

    def committed() -> dict[str, str]:
        mine = [x for x in c.rows(None, duplicates=True, **query) if x.trial in ids]
        firsts, dups = split_duplicates(mine)
        duplicates[:] = dups
        return {x.trial: x.cell for x in firsts}

    d = c.dispatcher
    d.open_stage(stage, trials, why_not(c, version_round if learned else rnd))
    say(f"  {stage}: {len(trials)} trials for the fleet's cells ({d.live_cells() or 'none yet'})")
    deadline = time.monotonic() + c.recipe.stage_timeout_s
    last = hint = time.monotonic()
    left = len(trials)
    while left:
        c.procs.check(c.services)
        if time.monotonic() > deadline:
            raise RecipeError(f"stage {stage} ran past recipe.stage_timeout_s")
        try:
            left = d.tick(committed())
        except BusError as exc:  # the store is slow or away: the leases keep running
            say(f"  {stage}: the store did not list the episodes ({exc}); retrying")
        for event in d.take_events():
            say(f"  {stage}: {event}")
        now = time.monotonic()
        live = d.live_cells()
        if now - hint > NO_CELLS_HINT_S and (not live or set(d.refusals()) == set(live)):
            hint = now
            refused = d.refusals()
            say(
                f"  {stage}: no cell can run its trials ("
                + "; ".join(f"{k}: {v}" for k, v in refused.items())
                + ")"
                if refused
                else f"  {stage}: no cell has joined"
            )
            say(
                f"  {stage}: start one with: autoil actor --join --cell CELL --env "
                f"{c.recipe.task} --config {c.config_path} --connect {c.endpoint}"
            )
        if left and now - last > 10:
            last = now
            with contextlib.suppress(BusError):
                say(f"  {stage}: {progress()} on {len(d.live_cells())} cells")
        if left:
            time.sleep(0.5)
    placed = {
        "trials": len(trials),
        "cells": d.placement(),
        "reissued": d.reissued(),
        "duplicates": sorted(x.episode_id for x in duplicates),
    }
    say(
        f"  {stage}: {len(trials)} trials on "
        + ", ".join(f"{k} {v['trials']}" for k, v in placed["cells"].items())
        + (f"; {placed['reissued']} run again after a lost lease" if placed["reissued"] else "")
    )
    return placed
