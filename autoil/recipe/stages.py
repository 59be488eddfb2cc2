"""The stages of the recipe, each ``stage(conductor, round) -> record`` (the record goes into
``DIR/state.json``); :data:`STAGES` maps a stage name's kind (``human-0`` -> ``human``) to it."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from typing import Any

from autoil.recipe.config import MAX_BATCHES, RecipeError, auto_seed, guided_label, human_seed
from autoil.recipe.context import StageContext
from autoil.recipe.procs import REPO, say


def human(c: StageContext, _rnd: int) -> dict[str, Any]:
    r = c.recipe
    if r.human == "robomimic":
        if not c.rows(source="human"):
            log = c.procs.logs / "import.log"
            with log.open("a") as f:
                code = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "autoil.cli",
                        "episodes",
                        "import",
                        "--format",
                        "robomimic",
                        c.human_file,
                        "--task",
                        r.task,
                        "--run-id",
                        c.state.run_id,
                        *c.bus_flags(),
                    ],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    cwd=REPO,
                ).returncode
            if code != 0:
                raise RecipeError(f"importing {c.human_file} failed; see {log}")
    else:
        have = len(c.rows(source="human"))
        missing = r.n_human - have
        if missing > 0:
            if have:
                say(f"  human: {have} demonstrations already stored, collecting {missing}")

            def progress() -> str:
                rows = c.rows(source="human")
                ok = sum(bool(x.env_success) for x in rows)
                return f"{len(rows)}/{r.n_human} demonstrations ({ok} successful)"

            seeds = [human_seed(k, have) for k in range(r.actors)]
            c.run_cells(
                "human",
                0,
                "scripted",
                c.split(missing),
                progress,
                source="human",
                seeds=seeds,
                resets=r.resets,
            )
        c.wait_committed(lambda: len(c.rows(source="human")), r.n_human, "demos")
    rows = c.rows(source="human")
    if not rows:
        raise RecipeError("no human demonstrations: nothing to train on")
    return {
        "episodes": len(rows),
        "successes": sum(bool(x.env_success) for x in rows),
        "operator_s": round(sum(x.operator_s for x in rows), 2),
    }


def collect(c: StageContext, rnd: int) -> dict[str, Any]:
    r = c.recipe
    version = c.state.stages[f"train-{rnd - 1}"]["version"]
    if r.n_autonomous_kept:
        return collect_kept(c, rnd, version)

    def count() -> int:
        return len(c.rows(source="autonomous", round=rnd))

    def progress() -> str:
        rows = c.rows(source="autonomous", round=rnd)
        ok = sum(x.label == "success" for x in rows)
        return f"{len(rows)}/{r.n_autonomous} rollouts of {version} ({ok} tagged success)"

    have = count()
    if have < r.n_autonomous:
        seeds = [auto_seed(rnd, k, have) for k in range(r.actors)]
        c.run_cells(
            f"collect-{rnd}",
            rnd,
            "learned",
            c.split(r.n_autonomous - have),
            progress,
            source="autonomous",
            seeds=seeds,
            version=version,
            version_round=rnd - 1,
            resets=r.resets,
            variant=r.collect_variant,
        )
    _wait_tagged(c, rnd, r.n_autonomous)
    return _collect_record(c, rnd, version, batches=1)


def _wait_tagged(c: StageContext, rnd: int, want: int) -> None:
    """Wait until ``want`` rollouts of round ``rnd`` are committed and tagged (the success
    service may lag the last commits a little)."""

    def count() -> int:
        return len(c.rows(source="autonomous", round=rnd))

    c.wait_committed(count, want, "rollouts")
    c.wait_committed(
        lambda: count() - len(c.rows(source="autonomous", round=rnd, label="untagged")),
        want,
        "tagged rollouts (is the success service tagging? see its log)",
    )


def _kept(r: Any, row: Any) -> bool:
    """Does filter F keep this (tagged) rollout?"""
    return r.filter == "all" or row.label == "success"


def _collect_record(c: StageContext, rnd: int, version: str, batches: int) -> dict[str, Any]:
    r = c.recipe
    rows = c.rows(source="autonomous", round=rnd)
    kept = sum(_kept(r, x) for x in rows)
    return {
        "policy_version": version,
        "rollouts": len(rows),
        "tagged_success": sum(x.label == "success" for x in rows),
        "env_success": sum(bool(x.env_success) for x in rows),
        "kept": kept,
        "kept_for_training": min(kept, r.n_autonomous_kept) if r.n_autonomous_kept else kept,
        "collection_success_rate": round(kept / len(rows), 4) if rows else None,
        "batches": batches,
    }


def next_batch(
    need: int, attempts: int, kept: int, cap: int, actors: int, last: bool, keep_all: bool = False
) -> int:
    """Rollouts of the next batch: enough for ``need`` more kept ones at the rate seen so far
    (at least 1 in 5 assumed, so a weak start does not ask for hundreds; every one when F keeps
    all), a multiple of the cells, within the cap; the last allowed batch takes all that is
    left."""
    left = cap - attempts
    if last:
        return left
    if keep_all:
        return min(left, need)
    rate = max(kept / attempts, 0.2) if attempts else 0.5
    want = math.ceil(need / rate)
    return max(1, min(left, math.ceil(want / actors) * actors))


def collect_kept(c: StageContext, rnd: int, version: str) -> dict[str, Any]:
    """Collect round ``rnd`` until ``n_autonomous_kept`` rollouts pass F, in batches
    (:func:`next_batch`), at most ``attempts_per_round`` rollouts; RecipeError at the cap."""
    r = c.recipe
    want, cap = r.n_autonomous_kept, r.attempts_per_round
    batch = 0
    while True:
        rows = c.rows(source="autonomous", round=rnd)
        attempts, kept = len(rows), sum(_kept(r, x) for x in rows if x.label is not None)
        if kept >= want:
            return _collect_record(c, rnd, version, batches=batch)
        if attempts >= cap or batch >= MAX_BATCHES:
            raise RecipeError(
                f"round {rnd}: {kept} of the {want} kept rollouts wanted after {attempts} attempts "
                f"(cap {cap}: recipe.max_autonomous_attempts) - policy {version} is too weak for "
                "recipe.n_autonomous_kept; lower it, raise the cap, or train pi longer"
            )
        n = next_batch(
            want - kept,
            attempts,
            kept,
            cap,
            r.actors,
            last=batch == MAX_BATCHES - 1,
            keep_all=r.filter == "all",
        )
        say(
            f"  collect-{rnd}: batch {batch + 1}: {n} rollouts ({kept}/{want} kept after "
            f"{attempts})"
        )

        def progress(base: int = attempts, n: int = n) -> str:
            rows = c.rows(source="autonomous", round=rnd)
            ok = sum(_kept(r, x) for x in rows if x.label is not None)
            return f"{len(rows) - base}/{n} rollouts of batch ({ok}/{want} kept so far)"

        seeds = [auto_seed(rnd, k, attempts) for k in range(r.actors)]
        stage = f"collect-{rnd}" + (f"-b{batch}" if batch else "")
        c.run_cells(
            stage,
            rnd,
            "learned",
            c.split(n),
            progress,
            source="autonomous",
            seeds=seeds,
            version=version,
            version_round=rnd - 1,
            resets=r.resets,
            batch=batch,
            variant=r.collect_variant,
        )
        _wait_tagged(c, rnd, attempts + n)
        batch += 1


def train_params(r: Any, rnd: int, run_id: str, parent: str = "") -> dict[str, str]:
    """The learner's selection for round ``rnd`` of recipe ``r`` (``TrainRequest.params``)."""
    params = {"run_id": run_id, "max_round": str(rnd), "filter": r.filter}
    if rnd == 0:  # pi_0 <- A on D_H: the human demonstrations are the whole mixture
        params["sources"] = "human"
    elif r.autonomous_data == "latest":  # the study's: round i's rollouts only
        params["min_round"] = str(rnd)
    if parent:
        params["init_version"] = parent
    if rnd and r.n_autonomous_kept:  # the first K kept of each round, by seed
        params["max_autonomous_per_round"] = str(r.n_autonomous_kept)
    if rnd and r.guided_only:  # the guided rollouts, not the ordinary ones
        first = rnd if r.autonomous_data == "latest" else 1
        params["autonomous_collections"] = ",".join(map(guided_label, range(first, rnd + 1)))
    if rnd and r.train_mode == "pretrain_finetune":
        params["pretrain_steps"] = str(r.pretrain_steps)
    return params


def train(c: StageContext, rnd: int) -> dict[str, Any]:
    r = c.recipe
    mode = "scratch" if rnd == 0 else r.train_mode
    steps = (r.steps_first if rnd == 0 else r.steps) or c.experiment_of(rnd).train.steps
    parent = c.state.stages[f"train-{rnd - 1}"]["version"] if mode == "finetune" else ""
    params = train_params(r, rnd, c.state.run_id, parent)
    if r.novelty and rnd:  # the ensemble of stage ensemble-rnd weights the autonomous windows
        params["novelty_ensemble"] = ",".join(c.state.stages[f"ensemble-{rnd}"]["versions"])
    res, request_id = request_training(c, rnd, mode, steps, params, f"train-{rnd}")
    from learner.selection import select_rows, split_unusable

    human, auto, unusable = select_rows(
        c.rows(source="human", collection=None),
        c.rows(source="autonomous", collection=None),
        params,
    )
    m = dict(res.metrics)
    if int(m.get("data/episodes", -1)) != len(human) + len(auto):
        raise RecipeError(
            f"the learner trained on {m.get('data/episodes')} episodes, the "
            f"store lists {len(human) + len(auto)} for round {rnd}"
        )
    return {
        "version": res.version,
        "mode": mode,
        "steps": steps,
        "request_id": request_id,
        "params": params,
        "pretrain_steps": r.pretrain_steps if mode == "pretrain_finetune" else 0,
        "metrics": m,
        "human_ids": sorted(x.episode_id for x in human),
        "autonomous_ids": sorted(x.episode_id for x in auto),
        "autonomous_by_round": {str(i): sum(x.round == i for x in auto) for i in range(1, rnd + 1)},
        "guided_ids": sorted(x.episode_id for x in human + auto if x.collection),
        # left out for want of a usable tag (untagged, or tagged error): counted and named
        **dict(zip(("untagged_skipped_ids", "error_skipped_ids"), split_unusable(unusable))),
    }


def request_training(
    c: StageContext, rnd: int, mode: str, steps: int, params: dict[str, str], name: str
) -> tuple[Any, str]:
    """Ask the learners to train round ``rnd``'s policy and wait for the result, printing
    progress; (the successful ``TrainResult``, its request id); RecipeError otherwise."""
    from bus.messages import TrainRequest, TrainResult

    r = c.recipe
    request_id = f"{c.state.run_id}-{name}-{int(time.time())}"
    results: list[TrainResult] = []
    done = threading.Event()

    def on_result(_k: str, res: TrainResult) -> None:
        results.append(res)
        done.set()

    c.bus.subscribe(c.bus.keys.train_result(request_id), TrainResult, on_result)
    c.train_progress.clear()
    req = TrainRequest(
        request_id=request_id,
        policy=c.policy_of(rnd),
        round=rnd,
        mode=mode,
        steps=steps,
        params=params,
    )
    ack = _ask_learners(c, req)
    if not ack.ok:
        raise RecipeError(f"the learner refused {name}: {ack.reason}")
    t0 = time.monotonic()
    last = 0.0
    while not done.wait(1.0):
        c.procs.check(c.services)
        if time.monotonic() - t0 > r.stage_timeout_s:
            raise RecipeError(f"{name} ran past recipe.stage_timeout_s")
        if time.monotonic() - last > 15:
            last = time.monotonic()
            elapsed = time.monotonic() - t0
            say(f"  {name}: {train_progress(c.train_progress, steps, elapsed)}")
    res = results[0]
    if not res.ok:
        raise RecipeError(f"{name} failed: {res.reason}; see {c.procs.logs / 'learner.log'}")
    return res, request_id


def evaluate(c: StageContext, rnd: int) -> dict[str, Any]:
    """Round ``rnd``'s policy on the seeded trials from rho_0, then on each of
    ``recipe.eval_variants`` (the same trial seeds, each variant's episodes marked by their
    collection ``eval-<variant name>``)."""
    from actors.sim.variants import variant_name

    record = _evaluate_on(c, rnd, "", f"eval-{rnd}", "")
    variants = {}
    for spec in c.recipe.eval_variants:
        name = variant_name(spec)
        variants[spec] = _evaluate_on(c, rnd, spec, f"eval-{rnd}-{name}", f"eval-{name}")
    if variants:
        record["variants"] = variants
    return record


def _evaluate_on(
    c: StageContext, rnd: int, variant: str, stage: str, collection: str
) -> dict[str, Any]:
    r = c.recipe
    version = c.state.stages[f"train-{rnd}"]["version"]
    wanted = set(range(r.eval_seed, r.eval_seed + r.eval_trials))

    def firsts() -> dict[int, Any]:
        out: dict[int, Any] = {}
        for x in c.rows(source="evaluation", policy_version=version, collection=collection):
            if x.seed in wanted and x.seed not in out:
                out[x.seed] = x
        return out

    def progress() -> str:
        f = firsts()
        ok = sum(bool(x.env_success) for x in f.values())
        return f"{len(f)}/{r.eval_trials} trials of {version} ({ok} successes)"

    have = firsts()
    if len(have) < r.eval_trials:
        # cell k: a contiguous block of the trial seeds (the whole set again on resume;
        # only the first rollout per seed counts)
        counts = c.split(r.eval_trials)
        seeds = [r.eval_seed + sum(counts[:k]) for k in range(r.actors)]
        c.run_cells(
            stage,
            rnd,
            "learned",
            counts,
            progress,
            source="evaluation",
            seeds=seeds,
            version=version,
            version_round=rnd,
            horizon=c.eval_horizon,
            success_rule=r.eval_rule,
            variant=variant,
            collection=collection,
        )
    c.wait_committed(lambda: len(firsts()), r.eval_trials, "evaluation trials")
    f = firsts()
    from autoil.results.stats import wilson_interval

    ok = sum(bool(x.env_success) for x in f.values())
    reached = _stages_reached(c.recipe.task, [f[s].stages for s in sorted(f)])
    lo, hi = wilson_interval(ok, len(f))
    return {
        "policy_version": version,
        "trials": len(f),
        "successes": ok,
        "success_rate": ok / len(f),
        "ci95": [round(lo, 4), round(hi, 4)],
        "seeds": [r.eval_seed, r.eval_seed + r.eval_trials - 1],
        "noise_seeds": "trial seed",
        "success_rule": r.eval_rule,
        "horizon": c.eval_horizon,
        "initial_states": variant or "rho_0",
        "tag_agreement": sum((x.label == "success") == bool(x.env_success) for x in f.values())
        / len(f),
        "episode_ids": [f[s].episode_id for s in sorted(f)],
        # per trial, in seed order: what the report's paired comparisons are built from
        "trial_seeds": sorted(f),
        "outcomes": [int(bool(f[s].env_success)) for s in sorted(f)],
        "trial_cells": [f[s].cell for s in sorted(f)],
        "stages": reached,
    }


def _stages_reached(task: str, entries: list[str]) -> dict[str, Any] | None:
    """{"n": trials, stage: how many reached it} of the task's stages (actors.sim.stages), from
    the store's rows of the trials (``EpisodeRow.stages``); None for a task without stages."""
    from actors.sim.stages import stage_counts, stages_of

    names = stages_of(task)
    if not names:
        return None
    return {"n": len(entries), **stage_counts(entries, names)}


def _ask_learners(c: StageContext, req: Any) -> Any:
    """Send ``req`` to the learners (with algorithm B there are two, each refusing the other's
    policy): the acceptance of the one that trains ``req.policy``, else the first refusal."""
    from bus import codec
    from bus.errors import BusTimeout
    from bus.messages import ErrorReply, TrainResult

    replies = []
    for _key, payload in c.bus.query_all(
        c.bus.keys.train_request(), req, timeout_s=30, every=True, await_server=True
    ):
        reply = codec.decode(payload, (TrainResult, ErrorReply))
        if isinstance(reply, TrainResult) and reply.ok:
            return reply
        replies.append(reply)
    if not replies:
        raise BusTimeout(f"no learner answered on {c.bus.keys.train_request()} within 30 s")
    first = replies[0]
    if isinstance(first, ErrorReply):
        return TrainResult(request_id=req.request_id, ok=False, reason=first.message)
    return first


def train_progress(p: dict[str, float], steps: int, elapsed: float) -> str:
    """One progress line; ``p`` is the newest learner telemetry, ``p["_at"]`` when it came."""
    step = int(p.get("charts/step", 0))
    if not step:
        return f"{elapsed:.0f} s (fetching episodes / building the dataset)"
    since = max(0.0, time.monotonic() - p["_at"]) if "_at" in p else 0.0
    at_step = max(1e-9, elapsed - since)  # the stage's time when that step was reported
    eta = max(0.0, at_step / step * max(0, steps - step) - since)
    return (
        f"step {step}/{steps} loss {p.get('losses/train', math.nan):.4f} "
        f"{p.get('timing/samples_per_s', 0):.0f} samples/s, ETA {eta:.0f} s"
    )


STAGES = {"human": human, "collect": collect, "train": train, "eval": evaluate}
"""The core stages; the strategies' (``guide``, ``ensemble``) are in autoil.recipe.strategies."""
