"""The study's strategies, each shown by what it does to the data (autoil.recipe.strategies):

* failure-guided collection starts every episode from a failed rollout's initial state (the
  reset service fetches exactly those from a real store and plans to them), its random control
  from fresh rho_0 seeds, and a round with nothing failed stops with a clear error;
* its episodes enter round i's training (human ones too, never round 0's), outside the
  first-K rule, and ``guided_only`` drops the ordinary rollouts;
* the novelty ensemble is pi_{i-1}'s request again with other training seeds, not announced, and
  the learner trains the next round with the ensemble's weights (a real in-process learner);
* out-of-distribution variants parse strictly and start episodes where they say.
The whole recipe with every strategy at once runs in tests/recipe/test_run_strategies.py.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from autoil.recipe import strategies
from autoil.recipe.config import GUIDED_BATCH, RecipeConfig, RecipeError, batch_reset_seed0
from autoil.recipe.stages import train_params
from learner.selection import select_rows


@dataclass
class Row:
    episode_id: str
    source: str
    round: int
    label: str | None
    seed: int | None = None
    collection: str = ""
    env_success: bool = False
    operator_s: float = 0.0
    reset_target: str = ""


@dataclass
class FakeConductor:
    """The parts of the Conductor the guide and ensemble stages use."""

    recipe: RecipeConfig
    episodes: list[Row] = field(default_factory=list)
    calls: list[dict] = field(default_factory=list)
    data: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.state = SimpleNamespace(stages={"train-0": {"version": "v0"}})

    def rows(self, collection: str | None = "", **q):
        return [
            r
            for r in self.episodes
            if (collection is None or r.collection == collection)
            and all(getattr(r, k) == v for k, v in q.items())
        ]

    def split(self, n: int) -> list[int]:
        return [n]

    def run_cells(self, stage, rnd, policy, counts, progress, **kw):
        self.calls.append({"stage": stage, "policy": policy, **kw})
        for j in range(sum(counts)):
            self.episodes.append(
                Row(
                    f"g{j}",
                    kw["source"],
                    rnd,
                    "failure",
                    collection=kw["collection"],
                    operator_s=6.0,
                )
            )
        progress()

    def wait_committed(self, count, want, what, timeout_s=60.0):
        assert count() >= want, what


def _collected(c: FakeConductor) -> None:
    """Round 1's ordinary collection: 4 rollouts, two of them failed (seeds 7 and 3)."""
    c.episodes += [
        Row("a", "autonomous", 1, "success", 5),
        Row("b", "autonomous", 1, "failure", 7),
        Row("c", "autonomous", 1, "failure", 3),
        Row("d", "autonomous", 1, "success", 1),
    ]


@pytest.mark.parametrize(
    "mode", ["targeted_human", "targeted_autonomous", "random_human", "random_autonomous"]
)
def test_guided_collection_asks_for_the_failed_starts_or_fresh_draws(mode):
    c = FakeConductor(RecipeConfig(rounds=1, guided=mode, n_guided=3))
    _collected(c)
    rec = strategies.guide(c, 1)
    (call,) = c.calls
    human, targeted = mode.endswith("human"), mode.startswith("targeted")
    assert call["explicit_ids"] == (("c", "b") if targeted else ())  # failed ones, by seed
    assert call["resets"] and call["batch"] == GUIDED_BATCH and call["collection"] == "guided-1"
    assert (call["source"], c.calls[0]["policy"]) == (
        ("human", "scripted") if human else ("autonomous", "learned")
    )
    if not human:
        assert call["version"] == "v0" and call["version_round"] == 0  # pi_{i-1}
    assert rec["episodes"] == 3 and rec["targets"] == (["c", "b"] if targeted else [])
    assert rec["operator_s"] == (18.0 if human else 0.0)  # human seconds count as effort
    # its seeds are the round's own, apart from every batch of the ordinary collection
    firsts = {batch_reset_seed0(1, False, b, 0) for b in range(GUIDED_BATCH)}
    assert batch_reset_seed0(1, False, GUIDED_BATCH, 0) not in firsts


def test_a_resumed_guided_collection_goes_on_with_the_next_failed_starts():
    c = FakeConductor(RecipeConfig(rounds=1, guided="targeted_human", n_guided=3))
    _collected(c)
    c.episodes.append(Row("g-old", "human", 1, None, collection="guided-1"))  # before a crash
    strategies.guide(c, 1)
    (call,) = c.calls
    assert call["explicit_ids"] == ("b", "c")  # the second failed start (by seed) first


def test_targeting_a_round_without_failures_is_a_clear_error(monkeypatch):
    c = FakeConductor(RecipeConfig(rounds=1, guided="targeted_human", n_guided=2))
    c.episodes += [Row("a", "autonomous", 1, "success", 5)]
    with pytest.raises(RecipeError, match="none of round 1's 1 rollouts failed.*random_human"):
        strategies.guide(c, 1)
    assert not c.calls


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"guided": "targeted"}, "recipe.guided must be one of"),
        ({"guided": "targeted_human"}, "n_guided >= 1"),
        ({"guided": "random_human", "n_guided": 2, "resets": False}, "resets = true"),
        ({"guided_only": True}, "guided_only needs recipe.guided"),
        ({"collect_variant": "object_xy_scale=0"}, "positive number"),
        ({"collect_variant": "object_xy_scale=0.5"}, "must be > 1"),
        ({"eval_variants": ("colour=red",)}, "KEY=VALUE"),
        ({"eval_variants": ("",)}, "empty variant is rho_0"),
        ({"eval_variants": ("object_xy_scale=2", "object_xy_scale=2")}, "twice"),
    ],
)
def test_bad_strategy_settings_are_clear_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        RecipeConfig(rounds=1, **bad)


def test_guided_episodes_enter_their_round_and_only_it():
    human = [Row("h0", "human", 0, None), Row("h1", "human", 1, None, collection="guided-1")]
    auto = [
        Row("a1", "autonomous", 1, "success"),
        Row("a2", "autonomous", 1, "success"),
        Row("g1", "autonomous", 1, "success", collection="guided-1"),
        Row("g2", "autonomous", 1, "failure", collection="guided-1"),
    ]

    def ids(rnd: int, **recipe) -> list[str]:
        r = RecipeConfig(rounds=1, **recipe)
        h, a, _ = select_rows(human, auto, train_params(r, rnd, "run"))
        return sorted(x.episode_id for x in h + a)

    assert ids(0) == ["h0"]  # pi_0: the original demonstrations only, never a later round's
    assert ids(1, guided="random_human", n_guided=1) == ["a1", "a2", "g1", "h0", "h1"]
    # N_A counted in kept rollouts: the first K ordinary ones, the guided ones beside them
    assert ids(1, n_autonomous_kept=1) == ["a1", "g1", "h0", "h1"]
    # guided_only: the round's ordinary rollouts only found the failures
    assert ids(1, guided="targeted_autonomous", n_guided=2, guided_only=True) == ["g1", "h0", "h1"]


def test_the_ensemble_is_the_rounds_request_again_with_other_seeds(monkeypatch):
    asked = []

    def fake_training(c, rnd, mode, steps, params, name):
        asked.append((rnd, mode, steps, params, name))
        return SimpleNamespace(version=f"v0-s{params['seed']}"), name

    monkeypatch.setattr(strategies, "request_training", fake_training)
    c = FakeConductor(RecipeConfig(rounds=2, novelty=True), data={"novelty": {"members": 3}})
    c.experiment_of = lambda rnd: SimpleNamespace(train=SimpleNamespace(seed=42))
    prev = {
        "version": "v1",
        "mode": "finetune",
        "steps": 50,
        "params": {"run_id": "run", "max_round": "1", "init_version": "v0"},
    }
    c.state.stages["train-1"] = prev
    rec = strategies.ensemble(c, 2)
    assert rec["versions"] == ["v1", "v0-s43", "v0-s44"] and rec["train_seeds"] == [42, 43, 44]
    for rnd, mode, steps, params, _ in asked:  # the same request as train-1, seeds aside
        assert (rnd, mode, steps) == (1, "finetune", 50)
        assert params == {**prev["params"], "announce": "false", "seed": params["seed"]}


def test_recipe_keys_share_round_0_and_the_collection_across_strategies():
    from autoil.recipe.keys import stage_keys

    base = tomllib.loads((Path(__file__).parent / "tiny_strategies.toml").read_text())
    plain = {
        **base,
        "recipe": {
            k: v
            for k, v in base["recipe"].items()
            if k not in ("guided", "n_guided", "novelty", "guided_by_operator")
        },
    }
    plain.pop("novelty")
    a = stage_keys(base, RecipeConfig(**base["recipe"]).stages())
    b = stage_keys(plain, RecipeConfig(**plain["recipe"]).stages())
    for stage in ("human", "train-0", "eval-0", "collect-1"):
        assert a[stage] == b[stage], stage  # one pi_0 and one collection for both cells
    assert a["train-1"] != b["train-1"]
    other = {
        **base,
        "recipe": {**base["recipe"], "guided": "random_human", "guided_by_operator": False},
    }
    c = stage_keys(other, RecipeConfig(**other["recipe"]).stages())
    assert c["collect-1"] == a["collect-1"] and c["guide-1"] != a["guide-1"]


def test_variants_parse_strictly():
    from actors.sim.variants import parse_variant, variant_name
    from bus.keys import check_id

    assert parse_variant("") == {}
    assert parse_variant("object_xy_scale=2, object_mass_scale=0.5") == {
        "object_xy_scale": 2.0,
        "object_mass_scale": 0.5,
    }
    assert variant_name("object_mass_scale=3,object_xy_scale=1.5") == (
        "object_xy_scale-1.5-and-object_mass_scale-3"
    )
    for spec in (
        "object_xy_scale=1.5,object_mass_scale=0.25",
        "object_mass_scale=1e-3",
        "object_xy_scale=1e10",
    ):
        check_id("eval-" + variant_name(spec), "collection")  # a label an actor accepts
    for bad in (
        "object_xy_scale",
        "object_xy_scale=x",
        "object_xy_scale=-1",
        "size=2",
        "object_xy_scale=2,object_xy_scale=3",
        "object_mass_scale=inf",
    ):
        with pytest.raises(ValueError):
            parse_variant(bad)


def test_reset_service_plans_to_exactly_the_named_stored_episodes(store_factory, tmp_path):
    """``reset.explicit_episode_ids`` (what the conductor gives a targeted collection's reset
    service): the initial states of those stored episodes, fetched over the bus, in order; an id
    the store lacks stops the service at start."""
    from bus.errors import ConfigError
    from episodes.store_client import send_episode
    from episodes.synthetic import synthetic_episode
    from reset_service.config import ResetConfig
    from reset_service.service import ResetService

    s = store_factory()
    eps = [synthetic_episode(f"f{i}", 5, seed=i) for i in range(3)]
    for ep in eps:
        send_episode(s.client, ep)

    def draws(ids: tuple[str, ...]) -> list:
        svc = ResetService(
            s.client,
            ResetConfig(
                explicit_episode_ids=ids,
                explicit_fraction=1.0,
                accounting_path=str(tmp_path / "acc.json"),
            ),
        )
        try:
            svc.start()
            return [svc._dist("Lift").draw() for _ in range(4)]
        finally:
            svc.telemetry.close()

    got = draws(("f2", "f0"))
    assert [d.target_id for d in got] == ["ep-f2", "ep-f0", "ep-f2", "ep-f0"]
    np.testing.assert_array_equal(got[0].state.flat_state, eps[2].initial_state.flat_state)
    np.testing.assert_array_equal(got[1].state.flat_state, eps[0].initial_state.flat_state)
    with pytest.raises(ConfigError, match="cannot fetch nope"):
        draws(("nope",))


def test_a_person_sets_up_each_targeted_start_when_asked(store_factory, tmp_path):
    """``[reset] explicit_by_operator`` (``recipe.guided_by_operator``): no plan goes to the cell;
    an operator request of kind ``set_scene`` names the target and its recorded positions, and
    only the person's resolution sends the check plan, to exactly that state, their seconds in
    the accounting."""
    from bus import messages as m
    from episodes.store_client import send_episode
    from episodes.synthetic import synthetic_episode
    from reset_service.config import ResetConfig
    from reset_service.service import ResetService
    from tests.conftest import wait_for

    s = store_factory()
    ep = synthetic_episode("f0", 5, seed=3)
    send_episode(s.client, ep)
    requests, plans = [], []
    s.client.subscribe(
        s.client.keys.operator_requests_all(), m.OperatorRequest, lambda _k, r: requests.append(r)
    )
    s.client.subscribe(
        s.client.keys.reset_plan("cell-0"), m.ResetPlan, lambda _k, p: plans.append(p)
    )
    svc = ResetService(
        s.client,
        ResetConfig(
            cells=("cell-0",),
            explicit_episode_ids=("f0",),
            explicit_fraction=1.0,
            explicit_by_operator=True,
            accounting_path=str(tmp_path / "acc.json"),
        ),
    )
    try:
        svc.start()
        svc._handle("status", m.CellStatus(cell="cell-0", state="ready"))
        wait_for(lambda: requests, 10, "the operator request")
        (req,) = requests
        assert req.kind == "set_scene" and "set the scene to ep-f0" in req.reason
        assert "robot0_eef_pos[:3] = (" in req.reason  # what the person is to set up
        assert svc.cells["cell-0"].phase == "operator" and not plans
        svc._handle(
            "resolved", m.OperatorResolution(request_id=req.request_id, operator="t", seconds=7.0)
        )
        wait_for(lambda: plans, 10, "the check plan")
        (plan,) = plans
        assert plan.primitive == "operator" and plan.target_id == "ep-f0"
        np.testing.assert_array_equal(plan.target.flat_state, ep.initial_state.flat_state)
        acc = svc.accounting.cell("cell-0")
        assert acc.operator_s == 7.0 and acc.operator_requests == 1 and acc.plans == 1
    finally:
        svc.telemetry.close()


from tests.replay_store.conftest import store_factory  # noqa: E402,F401 - the in-process store


class _Recorder:
    """Keeps what the collector finishes an episode with."""

    def begin(self, episode_id):
        self.steps = 0

    def add(self, *a):
        self.steps += 1

    def finish(self, meta, init):
        self.meta, self.init = meta, init

    def abandon(self):
        pass


class _Still:
    """A policy that holds still (zero deltas, gripper open)."""

    def reset(self):
        pass

    def predict_action(self, history):
        return np.zeros((1, 7), np.float32)


def test_variant_cells_start_out_of_distribution():
    """A cell of variant ``object_xy_scale=3,object_mass_scale=3`` starts its seeded episodes
    with the cube 3 times as far from the placement centre as rho_0 would (mostly outside
    rho_0's box) and heavier, and records the variant and collection in the metadata."""
    from actors.collect import Collector, CollectorIdentity
    from actors.runner import EpisodeLimits
    from actors.sim import reset_skills as skills
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    plain = RobosuiteCell(SimCellConfig(task="Lift", hard_reset=False))
    cell = RobosuiteCell(SimCellConfig(task="Lift", object_mass_scale=3.0, hard_reset=False))
    try:
        body = cell.env.sim.model.body_name2id(cell.env.cube.root_body)
        rec = _Recorder()
        collector = Collector(
            cell,
            _Still(),
            rec,
            CollectorIdentity(
                "c",
                "autonomous",
                collection="eval-x",
                variant="object_xy_scale=3,object_mass_scale=3",
            ),
            EpisodeLimits(max_steps=1),
            object_xy_scale=3.0,
        )
        box = skills.placement_bounds(plain.env)["cube"]
        ref = skills.sampler_reference(plain.env)["cube"][:2]
        wide = skills.placement_bounds(plain.env, 3.0)["cube"]
        for seed in range(6):
            plain.reset(seed=seed)
            base = plain.privileged()["cube_pos"]
            assert box.contains(base, 1e-6)
            collector.run_one(seed=seed)
            moved = cell.privileged()["cube_pos"]
            # the ring beyond rho_0's box (issue 40: every start out of distribution), along the
            # seed's own ray from the placement centre
            assert not box.contains(moved, 0.0) and wide.contains(moved, 3e-3), (seed, moved)
            a, b = moved[:2] - ref, base[:2] - ref
            assert np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99, seed
            assert cell.env.sim.model.body_mass[body] == pytest.approx(
                3.0 * plain.env.sim.model.body_mass[body]
            )
        assert rec.meta.extra["collection"] == "eval-x"
        assert rec.meta.extra["variant"] == "object_xy_scale=3,object_mass_scale=3"
    finally:
        cell.close()
        plain.close()


def test_report_pairs_each_variant_and_shows_each_strategy():
    """The report's strategy parts from stage records: every later round against round 0 on
    each evaluation variant, seed by seed; the guided and novelty tables."""
    from autoil.results import report_strategies as rs

    def ev(outcomes):
        return {
            "trials": 4,
            "successes": sum(outcomes),
            "success_rate": sum(outcomes) / 4,
            "ci95": [0.1, 0.9],
            "trial_seeds": [10, 11, 12, 13],
            "outcomes": outcomes,
            "initial_states": "object_xy_scale=2",
        }

    policies = [
        {
            "round": r,
            "version": f"v{r}",
            "evaluation": {**ev(o), "variants": {"object_xy_scale=2": ev(v)}},
        }
        for r, o, v in ((0, [0, 0, 1, 0], [0, 0, 0, 0]), (1, [1, 1, 1, 0], [1, 0, 1, 0]))
    ]
    (cmp,) = rs.variant_comparisons(policies)
    assert cmp["variant"] == "object_xy_scale=2" and cmp["difference"] == 0.5
    assert cmp["table"]["only_second"] == 2 and cmp["pairs"] == 4
    st = {
        "guide-1": {
            "mode": "targeted_human",
            "source": "human",
            "episodes": 2,
            "env_success": 1,
            "kept": 2,
            "operator_s": 12.0,
            "targets": ["a", "b"],
            "reset_targets": {"g0": "ep-a", "g1": "seed-5"},
        },
        "ensemble-1": {
            "members": 2,
            "versions": ["v0", "v0b"],
            "train_seeds": [42, 43],
            "kind": "action",
            "beta": 1.0,
        },
        "train-1": {"metrics": {"novelty/ess": 9.5, "novelty/windows": 10.0, "loss": 1.0}},
    }
    extra = rs.build(st, 1)
    assert extra["novelty"][0]["novelty/ess"] == 9.5 and "loss" not in extra["novelty"][0]
    rep = {
        "policies": [
            {
                **p,
                "evaluation": {
                    **p["evaluation"],
                    "variants": rs.evaluation_variants(p["evaluation"]),
                },
            }
            for p in policies
        ],
        **extra,
    }
    md = "\n".join(rs.markdown_lines(rep))
    assert "| `v1` | 1 | **0.75** [0.10, 0.90] 3/4 | **0.50** [0.10, 0.90] 2/4 |" in md
    assert "| 1 | targeted_human | 2 | 1 | 2 | 2 | 1 | 12 |" in md  # one of 2 from a failed start
    assert "| 1 | 2 (42, 43) | action | 1 | 10 |" in md and "collapsed" not in md
    rep["novelty"][0].update(
        {
            "novelty/ess": 1.0,
            "novelty/ess_fraction": 0.1 / 10,
            "beta": 200.0,
            "novelty/mean": 74.76,
            "novelty/max": 2624.0,
            "novelty/sd": 204.0,
        }
    )
    md = "\n".join(rs.markdown_lines(rep))  # the measured embedding scores: a heavy tail
    assert "Round 1's weights collapsed" in md and "with beta 200 it weighs 3.43e+05 times" in md
    assert "a beta near 2.55e+03 keeps it within e times" in md, md
    assert rs.effort_lines(rep) == ["| failure-guided human demonstrations | 2 (12 operator s) |"]
    assert rs.guided_human_s(rep) == {1: 12.0}
