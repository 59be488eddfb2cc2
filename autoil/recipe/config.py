"""The ``[recipe]`` table (:class:`RecipeConfig`), the run's state on disk (:class:`RunState`)."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from bus.errors import ConfigError
from bus.keys import check_id


class RecipeError(RuntimeError):
    """The run cannot go on; the message says why and what to do."""


@dataclass(frozen=True)
class RecipeConfig:
    """The ``[recipe]`` table: every knob of the recipe (the learner's are ``[policy] [train]
    [data]`` of the same file)."""

    name: str = "run"
    """Run name: the run id is ``<name>-<start time>``; recorded in every episode."""
    task: str = "Lift"
    """robosuite task of every cell."""
    n_human: int = 20
    """N_H: human demonstrations (``human = scripted``)."""
    human: str = "scripted"
    """Where they come from: ``scripted`` (the demonstrator on the run's cells) or ``robomimic``
    (import every demo of ``human_file``)."""
    human_file: str = ""
    """robomimic HDF5 file for ``human = robomimic``."""
    demo_quality: float = 0.9
    """Scripted demonstrator quality (1.0 crisp expert)."""
    rounds: int = 1
    """M: rounds of autonomous collection + retraining."""
    autonomous_data: Literal["latest", "all"] = "latest"
    """Which autonomous rollouts round i trains on, beside the human data: ``latest``, round
    i's only (the study's protocol for M > 1), or ``all`` rounds 1..i accumulated."""
    n_autonomous: int = 20
    """N_A: autonomous rollouts collected per round (before the filter); ignored when
    ``n_autonomous_kept`` counts N_A in kept episodes."""
    n_autonomous_kept: int = 0
    """N_A counted as the study counts it: collect each round until this many rollouts pass
    filter F (the first K by commit time are trained on), in batches sized by the collection's
    success rate so far; 0: collect ``n_autonomous`` attempts instead."""
    max_autonomous_attempts: int = 0
    """With ``n_autonomous_kept``: the most rollouts a round may take to reach it (0: 10 x
    n_autonomous_kept); reaching the cap stops the run, saying the policy is too weak."""
    filter: str = "success"
    """F on autonomous rollouts, by the success service's tags: ``success`` or ``all``."""
    train_mode: str = "scratch"
    """Algorithm B's mode: ``scratch``, ``finetune`` (from pi_{i-1}) or ``pretrain_finetune``."""
    steps_first: int = 0
    """Gradient steps of round 0 (0: ``[train].steps``)."""
    steps: int = 0
    """Gradient steps of rounds >= 1 (0: ``[train].steps``); with ``pretrain_finetune`` the
    fine-tuning phase's."""
    pretrain_steps: int = 0
    """``pretrain_finetune``: gradient steps of the pre-training phase on the autonomous
    episodes of rounds <= i before fine-tuning on the mixture (required, >= 1, for that mode)."""
    guided: str = ""
    """Failure-guided collection (the study's active learning), after each round's collection:
    ``targeted_human`` / ``targeted_autonomous`` collect ``n_guided`` episodes (scripted
    demonstrations / rollouts of pi_{i-1}) from the initial states of that collection's failed
    rollouts (the reset service's explicit states), ``random_human`` / ``random_autonomous`` as
    many from rho_0 (fresh seeds): the controls; empty: none. Needs ``resets``."""
    n_guided: int = 0
    """Episodes of each round's failure-guided collection (the same count for every mode)."""
    guided_by_operator: bool = False
    """A targeted collection's starts are set up by a person, as in a real cell: each one an
    operator request naming the target state (``[reset] explicit_by_operator``; ``autoil
    operator`` lists them; in simulation ``sim_operator_s`` answers and the cell restores the
    state), its seconds counted as human effort; false: the cell restores it (simulation)."""
    guided_radius_m: float = 0.02
    """A targeted collection's starts are drawn *near* the failures' initial states, as the study
    does: a fresh rho_0 seed (the robot's start and the policy's sampling noise) with each object
    at its pose in the failed start plus a uniform xy offset within this radius, metres
    (``[reset] explicit_near_radius_m``; recorded in the report). 0: the failed states restored
    exactly, seed included, so a rollout of the same checkpoint replays the failure bit for bit
    (a control, not the study's protocol)."""
    guided_only: bool = False
    """With ``guided``: round i trains on the human data and the guided episodes only (the round's
    ordinary collection then only finds the failures), not on the ordinary rollouts too."""
    novelty: bool = False
    """Novelty reweighting: before round i trains, stage ``ensemble-i`` trains ``[novelty]
    members - 1`` more policies on pi_{i-1}'s data (training seeds ``[train] seed + j``; stored,
    not announced); with pi_{i-1} they are the ensemble whose disagreement weights round i's
    autonomous windows (learner.novelty)."""
    collect_variant: str = ""
    """Collect the autonomous rounds from an out-of-distribution variant (``actors.sim.variants``:
    ``"object_xy_scale=2"`` through the reset service's rho'_0, ``"object_mass_scale=3"`` a heavier
    object); empty: rho_0. Evaluation stays on rho_0 (add it to ``eval_variants``)."""
    eval_variants: tuple[str, ...] = ()
    """Evaluate every policy also on these variants (same trial seeds; ``actors.sim.variants``),
    reported beside the in-distribution rate with paired comparisons."""
    eval_trials: int = 200
    """Seeded evaluation trials per policy."""
    eval_seed: int = 100_000
    """Trial i starts from seed ``eval_seed + i`` (initial state and sampling noise)."""
    eval_horizon: int = 0
    """Steps per evaluation trial; 0: the task's reference horizon
    (``actors.sim.robosuite_cell.REFERENCE_HORIZONS``, 400 for Lift, Can, Square)."""
    success_rule: str = "any"
    """How every episode of the run is scored — the human demonstrations, the autonomous
    collection (the env success filter F keeps, N_A, the collection rate) and the evaluation
    alike, recorded in the report: ``any`` (success at any step within the horizon, the episode
    stopping there: the reference protocol and ``autoil eval``'s default) or ``final`` (success
    at the last step, the episode stopping after 3 consecutive successes). The cells get it as
    ``actor.success_rule``; an ``[actor] success_rule`` that differs is an error."""
    eval_success_rule: str = ""
    """Evaluation's rule where it must differ from ``success_rule`` (empty: the same one). A
    different one is recorded as a warning in the report: F and the evaluation then count
    success differently."""
    actors: int = 2
    """K: cells (``autoil actor`` processes) of the run; with ``cells = "fleet"`` only the seed
    layout's K (a stage's trials are the seeds K local cells would run, so a local and a fleet
    run of one config run the same trials), not how many cells join."""
    cells: Literal["local", "fleet"] = "local"
    """Where the rollouts run: ``local``, the run's own ``recipe.actors`` cells (subprocesses);
    ``fleet``, every cell that joins on the bus (``autoil actor --join``, on any machine), each
    stage's trials leased to them one at a time (``autoil.recipe.dispatch``)."""
    lease_s: float = 30.0
    """``cells = "fleet"``: a trial goes back to the queue when its cell's heartbeat has not
    named it for this long (the cell died, was cut off, or stalled)."""
    resets: bool = True
    """Collection runs through ``autoil reset`` (plans, verification, accounting)."""
    reset_fail_prob: float = 0.0
    """Simulation: injected failure probability of every reset primitive."""
    sim_operator_s: float = 20.0
    """Simulation: a simulated operator resolves every operator request (a reset that failed
    ``max_retries + 1`` times) after this many seconds, counted as operator time in the effort
    account; 0: wait for a person (``autoil operator --resolve ID --seconds S``)."""
    stage_timeout_s: float = 6 * 3600.0
    """A stage taking longer than this stops the run."""

    def __post_init__(self) -> None:
        check_id(self.name, "recipe.name")
        check_id(self.task, "recipe.task")
        if self.human not in ("scripted", "robomimic"):
            raise ValueError(f"recipe.human must be 'scripted' or 'robomimic', got {self.human!r}")
        if self.human == "robomimic" and not self.human_file:
            raise ValueError("recipe.human = 'robomimic' needs recipe.human_file")
        if self.filter not in ("success", "all"):
            raise ValueError(f"recipe.filter must be 'success' or 'all', got {self.filter!r}")
        if self.train_mode not in ("scratch", "finetune", "pretrain_finetune"):
            raise ValueError(f"recipe.train_mode: unknown mode {self.train_mode!r}")
        for name in (
            "n_human",
            "rounds",
            "n_autonomous",
            "steps_first",
            "steps",
            "n_autonomous_kept",
            "max_autonomous_attempts",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"recipe.{name} must be >= 0")
        if self.eval_trials < 1 or self.actors < 1:
            raise ValueError("recipe.eval_trials and recipe.actors must be >= 1")
        if not 0.0 <= self.sim_operator_s <= 3600.0:
            raise ValueError("recipe.sim_operator_s must lie in [0, 3600]")
        if not 0.0 <= self.reset_fail_prob < 1.0:
            raise ValueError("recipe.reset_fail_prob must lie in [0, 1)")
        if self.train_mode == "pretrain_finetune" and self.rounds and self.pretrain_steps < 1:
            raise ValueError(
                "recipe.train_mode = 'pretrain_finetune' needs recipe.pretrain_steps "
                ">= 1 (the pre-training phase's gradient steps)"
            )
        if self.success_rule not in ("any", "final"):
            raise ValueError(
                f"recipe.success_rule must be 'any' or 'final', got {self.success_rule!r}"
            )
        if self.eval_success_rule not in ("", "any", "final"):
            raise ValueError(
                "recipe.eval_success_rule must be '' (recipe.success_rule), 'any' or 'final', "
                f"got {self.eval_success_rule!r}"
            )
        if self.eval_horizon < 0:
            raise ValueError("recipe.eval_horizon must be >= 0 (0: the task's reference horizon)")
        if self.max_autonomous_attempts and self.max_autonomous_attempts < self.n_autonomous_kept:
            raise ValueError("recipe.max_autonomous_attempts must be >= recipe.n_autonomous_kept")
        if self.guided not in GUIDED_MODES:
            raise ValueError(f"recipe.guided must be one of {GUIDED_MODES}, got {self.guided!r}")
        if self.guided and (self.n_guided < 1 or not self.resets):
            raise ValueError(
                "recipe.guided needs recipe.n_guided >= 1 and recipe.resets = true "
                "(its initial states go through the reset service)"
            )
        if self.cells not in ("local", "fleet"):
            raise ValueError(f"recipe.cells must be 'local' or 'fleet', got {self.cells!r}")
        if not 1.0 <= self.lease_s <= 3600.0:
            raise ValueError("recipe.lease_s must lie in [1, 3600]")
        if self.cells == "fleet" and self.guided:
            raise ValueError(
                "recipe.guided with cells = 'fleet': failure-guided starts restore stored "
                "states through a reset service, which fleet trials do not use yet; run it "
                "with cells = 'local'"
            )
        if self.guided_only and not self.guided:
            raise ValueError("recipe.guided_only needs recipe.guided")
        if not 0 <= self.guided_radius_m <= 0.5:
            raise ValueError(
                f"recipe.guided_radius_m must lie in [0, 0.5] m, got {self.guided_radius_m}"
            )
        if self.guided_by_operator and not self.guided.startswith("targeted"):
            raise ValueError("recipe.guided_by_operator needs a targeted recipe.guided mode")
        from actors.sim.variants import parse_variant

        for name, spec in [
            ("collect_variant", self.collect_variant),
            *(("eval_variants", v) for v in self.eval_variants),
        ]:
            if name == "eval_variants" and not parse_variant(spec):
                raise ValueError(
                    "recipe.eval_variants: an empty variant is rho_0, evaluated anyway"
                )
            try:
                parse_variant(spec)
            except ValueError as exc:
                raise ValueError(f"recipe.{name}: {exc}") from None
        if len(set(self.eval_variants)) != len(self.eval_variants):
            raise ValueError("recipe.eval_variants names a variant twice")
        check_seed_ranges(seed_ranges(self))

    @property
    def attempts_per_round(self) -> int:
        """The most rollouts a round collects: ``n_autonomous``, or with ``n_autonomous_kept``
        its cap (``max_autonomous_attempts``, default 10 x the kept count)."""
        if not self.n_autonomous_kept:
            return self.n_autonomous
        return self.max_autonomous_attempts or 10 * self.n_autonomous_kept

    @property
    def eval_rule(self) -> str:
        """The rule evaluation trials are scored by (``eval_success_rule``, else
        ``success_rule``)."""
        return self.eval_success_rule or self.success_rule

    def stages(self) -> list[str]:
        out = ["human", "train-0", "eval-0"]
        for i in range(1, self.rounds + 1):
            out += [
                f"collect-{i}",
                *([f"guide-{i}"] if self.guided else []),
                *([f"ensemble-{i}"] if self.novelty else []),
                f"train-{i}",
                f"eval-{i}",
            ]
        return out


GUIDED_MODES = ("", "targeted_human", "targeted_autonomous", "random_human", "random_autonomous")
"""``recipe.guided``: failure-guided collection (or its random controls); empty: none."""


HUMAN_SEED0, HUMAN_CELL_STRIDE = 0, 10_000
"""Human demonstrations without resets: cell k's episode j starts from seed 10,000 k + j."""
AUTO_SEED0, AUTO_ROUND_STRIDE, AUTO_CELL_STRIDE = 2_000_000, 100_000, 10_000
"""Autonomous rollouts without resets: round i, cell k, episode j: 2,000,000 + 100,000 i +
10,000 k + j."""
RESET_STAGE_SEED0, RESET_CELL_STRIDE, RESET_STAGE_SEEDS = 1_000_000, 10_000_000, 900_000
"""With resets, a stage's reset service draws rho_0 seeds from ``stage_reset_seed0`` + an attempt
offset (< 100,000) on, one per draw; cell k's distribution is offset by 10,000,000 k (``autoil
reset``); a stage owns the 900,000 seeds from its base per cell (the offset plus 800,000 draws)."""


def human_seed(k: int, have: int) -> int:
    """First seed of human cell ``k`` (no resets) when ``have`` demonstrations are stored."""
    return HUMAN_SEED0 + HUMAN_CELL_STRIDE * k + have


def auto_seed(rnd: int, k: int, have: int) -> int:
    """First seed of autonomous cell ``k`` of round ``rnd`` (no resets)."""
    return AUTO_SEED0 + AUTO_ROUND_STRIDE * rnd + AUTO_CELL_STRIDE * k + have


def stage_reset_seed0(rnd: int, human: bool) -> int:
    """Base of a stage's rho_0 seeds (before the attempt offset)."""
    return RESET_STAGE_SEED0 * (rnd + 1) + 100_000 * int(human)


MAX_BATCHES = 8
"""Collection batches of one stage (``n_autonomous_kept``): batch b's reset service draws from
``stage_reset_seed0 + 100,000 b`` + an attempt offset below 50,000, so the batches never share a
seed (each draws fewer than 50,000) and all stay inside the stage's 900,000."""
ATTEMPT_STRIDE = 5_000
"""Attempt a of a batch (the stage started for the (a+1)-th time: a resume after a crash) draws
from offset 5,000 (a mod 10): a resumed stage draws fresh seeds, and a run's seeds are a
function of its config and history, not of the clock (the same config, the same demonstrations
and rollouts). An attempt draws far fewer than 5,000 seeds unless its stage's attempts are set
that high."""


def guided_label(rnd: int) -> str:
    """``EpisodeRow.collection`` of round ``rnd``'s failure-guided episodes."""
    return f"guided-{rnd}"


GUIDED_BATCH = MAX_BATCHES
"""The failure-guided collection of round i draws its seeds as a ninth batch of the round's
collection stage (offset 800,000: still inside the stage's 900,000)."""


def batch_reset_seed0(rnd: int, human: bool, batch: int, attempt: int) -> int:
    """First rho_0 seed of ``batch`` of a stage on its ``attempt``-th start (0 the first)."""
    if not 0 <= batch <= GUIDED_BATCH:
        raise ValueError(f"batch {batch} outside 0..{GUIDED_BATCH}")
    if attempt < 0:
        raise ValueError(f"attempt {attempt} < 0")
    offset = ATTEMPT_STRIDE * (attempt % (50_000 // ATTEMPT_STRIDE))
    return stage_reset_seed0(rnd, human) + offset + 100_000 * batch


def seed_ranges(r: RecipeConfig) -> list[tuple[str, int, int]]:
    """Every seed range [lo, hi) the run's episodes can start from: (name, lo, hi)."""
    out = [("evaluation", r.eval_seed, r.eval_seed + r.eval_trials)]
    # a cell's range spans the stage's whole count: a resumed stage starts after what is stored
    stages = ([("human", 0, r.n_human)] if r.human == "scripted" else []) + [
        (f"autonomous round {i}", i, r.attempts_per_round) for i in range(1, r.rounds + 1)
    ]
    for name, rnd, n in stages:
        for k in range(r.actors):
            if r.resets and r.cells == "local":
                lo = stage_reset_seed0(rnd, name == "human") + RESET_CELL_STRIDE * k
                out.append((f"{name} cell {k} (reset draws)", lo, lo + RESET_STAGE_SEEDS))
            else:
                lo = human_seed(k, 0) if name == "human" else auto_seed(rnd, k, 0)
                out.append((f"{name} cell {k}", lo, lo + n))
    return out


def check_seed_ranges(ranges: list[tuple[str, int, int]]) -> None:
    """ValueError naming the first two ranges that overlap."""
    spans = sorted((lo, hi, name) for name, lo, hi in ranges if hi > lo)
    if not spans:
        return
    widest = spans[0]  # of the ranges so far, the one reaching furthest
    for lo, hi, name in spans[1:]:
        if lo < widest[1]:
            raise ValueError(
                f"seed ranges overlap: {widest[2]} [{widest[0]}, {widest[1]}) and "
                f"{name} [{lo}, {hi}); change recipe.eval_seed, recipe.actors or the "
                "episode counts"
            )
        if hi > widest[1]:
            widest = (lo, hi, name)


@dataclass
class RunState:
    """``DIR/state.json``: the run id, the config's hash, every finished stage's record and
    its key (:mod:`autoil.recipe.keys`: what a grid shares between runs)."""

    run_id: str
    config_hash: str
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    stage_keys: dict[str, str] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> RunState:
        data = json.loads(path.read_text())
        return cls(
            data["run_id"],
            data["config_hash"],
            dict(data["stages"]),
            dict(data.get("stage_keys", {})),
        )

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True))
        os.replace(tmp, path)


def check_algorithm_b(recipe: RecipeConfig, a: Any, b: Any) -> None:
    """ConfigError unless algorithm B can follow A: its own policy name (checkpoints and
    announcements are keyed by it) and no fine-tuning across policies (round 1 would start B
    from A's pi_0)."""
    from policies.algorithms import algorithm_of

    if recipe.novelty:
        raise ConfigError(
            "recipe.novelty with [policy_b]: the ensemble of pi_{i-1} and the "
            "policy it weights for would be different algorithms; use one "
            "algorithm"
        )
    if b.policy.name == a.policy.name:
        raise ConfigError(f"[policy_b] needs a name of its own (both are {a.policy.name!r})")
    if recipe.train_mode == "finetune" and recipe.rounds:
        raise ConfigError(
            f"recipe.train_mode = 'finetune' with [policy_b]: round 1 would fine-tune B "
            f"({algorithm_of(b.policy)} {b.policy.name!r}) from A's pi_0 ({algorithm_of(a.policy)} "
            f"{a.policy.name!r}); use 'scratch' or 'pretrain_finetune'"
        )
