"""The study's strategies as recipe stages, each ``stage(conductor, round) -> record``.

* ``guide-i`` (``recipe.guided``): failure-guided collection, the study's active learning. After
  round i's ordinary collection, ``targeted_human`` / ``targeted_autonomous`` collect
  ``recipe.n_guided`` scripted demonstrations / rollouts of pi_{i-1} *near* the initial states
  of that collection's *failed* rollouts: the conductor names those episodes to a reset service
  of the stage (``reset.explicit_episode_ids``, ``explicit_fraction = 1``,
  ``explicit_near_radius_m = recipe.guided_radius_m``), which fetches them from the store and
  plans every reset near one of their initial states, in order, cycling: a fresh seed (robot
  start, sampling noise) with the objects within the radius of their failed poses, so no attempt
  replays the failure it came from. The
  controls ``random_human`` / ``random_autonomous`` collect as many from rho_0 (fresh seeds of
  the round, :data:`autoil.recipe.config.GUIDED_BATCH`). The episodes carry round i and the
  collection label ``guided-i`` (``EpisodeRow.collection``); round i trains on them beside the
  human data (and the ordinary rollouts, unless ``recipe.guided_only``). Human ones are human
  demonstrations (their operator seconds count as human effort); autonomous ones pass filter F.
  With ``recipe.guided_by_operator`` each targeted start is set up by a person, as a real cell
  needs: the reset service sends an operator request naming the target state (``autoil
  operator`` lists it) instead of a plan, and checks the cell after the resolution; in
  simulation the scripted demonstrator then starts from the restored state.
* ``ensemble-i`` (``recipe.novelty``): ``[novelty] members - 1`` more trainings of pi_{i-1}'s
  request (same data, same steps and mode, training seeds ``[train] seed + j``; stored but not
  announced, so no cell swaps to them); with pi_{i-1} they are the ensemble whose disagreement
  weights round i's autonomous windows (``params["novelty_ensemble"]``, learner.novelty).
"""

from __future__ import annotations

from typing import Any

from autoil.recipe.config import GUIDED_BATCH, RecipeError, auto_seed, guided_label
from autoil.recipe.context import StageContext
from autoil.recipe.stages import request_training


def failure_targets(rows: list[Any]) -> list[str]:
    """The failed rollouts (newest tag ``failure``) among ``rows``, by (seed, id): the episodes
    whose initial states a targeted collection starts from."""
    failed = [x for x in rows if x.label == "failure"]
    return [
        x.episode_id
        for x in sorted(failed, key=lambda x: (x.seed is None, x.seed or 0, x.episode_id))
    ]


def guide(c: StageContext, rnd: int) -> dict[str, Any]:
    r = c.recipe
    human = r.guided.endswith("_human")
    source, label = ("human" if human else "autonomous"), guided_label(rnd)
    version = c.state.stages[f"train-{rnd - 1}"]["version"]
    targets: list[str] = []
    if r.guided.startswith("targeted"):
        ordinary = c.rows(source="autonomous", round=rnd)
        targets = failure_targets(ordinary)
        if not targets:
            raise RecipeError(
                f"guide-{rnd}: none of round {rnd}'s {len(ordinary)} rollouts failed, so there is "
                f"no initial state to target; collect more (recipe.n_autonomous) or use "
                f'recipe.guided = "random_{source if human else "autonomous"}"'
            )

    def rows() -> list[Any]:
        return c.rows(source=source, round=rnd, collection=label)

    def progress() -> str:
        got = rows()
        ok = sum(bool(x.env_success) for x in got)
        return f"{len(got)}/{r.n_guided} {r.guided} episodes ({ok} successful" + (
            f", from {len(targets)} failed starts)" if targets else ")"
        )

    have = len(rows())
    if have < r.n_guided:
        # a resumed stage goes on with the next failed starts, not the first ones again
        starts = targets[have % len(targets) :] + targets[: have % len(targets)] if targets else []
        c.run_cells(
            f"guide-{rnd}",
            rnd,
            "scripted" if human else "learned",
            c.split(r.n_guided - have),
            progress,
            source=source,
            seeds=[auto_seed(rnd, k, have) for k in range(r.actors)],
            version="" if human else version,
            version_round=-1 if human else rnd - 1,
            resets=True,
            batch=GUIDED_BATCH,
            variant=r.collect_variant,
            collection=label,
            explicit_ids=tuple(starts),
            by_operator=r.guided_by_operator,
        )
    c.wait_committed(lambda: len(rows()), r.n_guided, f"{r.guided} episodes")
    if not human:
        c.wait_committed(
            lambda: sum(x.label is not None for x in rows()),
            r.n_guided,
            "tagged guided rollouts (is the success service tagging?)",
        )
    got = rows()
    return {
        "mode": r.guided,
        "source": source,
        "collection": label,
        "policy_version": "none" if human else version,
        "episodes": len(got),
        "env_success": sum(bool(x.env_success) for x in got),
        "tagged_success": sum(x.label == "success" for x in got),
        "kept": len(got) if human or r.filter == "all" else sum(x.label == "success" for x in got),
        "operator_s": round(sum(x.operator_s for x in got), 2) if human else 0.0,
        "by_operator": r.guided_by_operator,
        "radius_m": r.guided_radius_m if targets else None,
        "targets": targets,
        "reset_targets": {x.episode_id: x.reset_target for x in got},
    }


def ensemble(c: StageContext, rnd: int) -> dict[str, Any]:
    from bus import config as cfglib
    from learner.novelty import NoveltyConfig

    ncfg = cfglib.load(NoveltyConfig, c.data, "novelty")
    prev = c.state.stages[f"train-{rnd - 1}"]
    seed0 = c.experiment_of(rnd - 1).train.seed
    params = {**prev["params"], "announce": "false"}
    versions, seeds = [prev["version"]], [seed0]
    for j in range(1, ncfg.members):
        res, _ = request_training(
            c,
            rnd - 1,
            prev["mode"],
            prev["steps"],
            {**params, "seed": str(seed0 + j)},
            f"ensemble-{rnd}-member-{j}",
        )
        versions.append(res.version)
        seeds.append(seed0 + j)
    return {
        "members": ncfg.members,
        "versions": versions,
        "train_seeds": seeds,
        "kind": ncfg.kind,
        "beta": ncfg.beta,
        "trained_like": f"train-{rnd - 1}",
    }


STAGES = {"guide": guide, "ensemble": ensemble}
