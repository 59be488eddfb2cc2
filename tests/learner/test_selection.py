"""Which episodes the learner trains a round on: the recipe's ``autonomous_data`` rule.

A real in-process store holds two human demonstrations and autonomous rollouts of rounds 1-3;
the learner's selection for round 3 is all of them under ``all`` and round 3's rollouts only
(beside the human data) under ``latest``, the study's protocol.
"""

from __future__ import annotations

from autoil.recipe.config import RecipeConfig
from bus.messages import TrainRequest
from episodes.store_client import send_episode
from episodes.synthetic import synthetic_episode
from learner.service import Learner, LearnerConfig
from learner.train import ExperimentConfig
from tests.conftest import wait_for
from tests.replay_store.conftest import store_factory  # noqa: F401 - the in-process store


def test_latest_trains_on_the_newest_round_only(store_factory, tmp_path):
    s = store_factory()
    for i in range(2):
        send_episode(s.client, synthetic_episode(f"h{i}", 10, seed=i, source="human"))
    for rnd in (1, 2, 3):
        for j in range(2):
            send_episode(
                s.client,
                synthetic_episode(
                    f"a{rnd}-{j}", 10, seed=10 * rnd + j, source="autonomous", round=rnd
                ),
            )
    learner = Learner(
        s.client,
        LearnerConfig(work_dir=str(tmp_path / "w"), autonomous_filter="all"),
        ExperimentConfig(),
    )
    try:

        def selected(**params: str) -> list[str]:
            learner.sync_episodes(
                TrainRequest(
                    request_id="r", policy="dp", round=3, mode="scratch", steps=1, params=params
                )
            )
            return learner.selection

        assert selected(max_round="3") == [
            "a1-0",
            "a1-1",
            "a2-0",
            "a2-1",
            "a3-0",
            "a3-1",
            "h0",
            "h1",
        ]
        assert selected(max_round="3", min_round="3") == ["a3-0", "a3-1", "h0", "h1"]
        assert selected(max_round="2", min_round="2") == ["a2-0", "a2-1", "h0", "h1"]
    finally:
        learner.hb.stop()
        learner.telemetry.close()
    assert RecipeConfig().autonomous_data == "latest"  # the study's protocol is the default


def test_the_recipe_asks_for_what_autonomous_data_says():
    from dataclasses import replace

    from autoil.recipe.stages import train_params

    latest = RecipeConfig(rounds=3)
    assert train_params(latest, 0, "run")["sources"] == "human"
    assert train_params(latest, 2, "run") == {
        "run_id": "run",
        "max_round": "2",
        "min_round": "2",
        "filter": "success",
    }
    assert "min_round" not in train_params(replace(latest, autonomous_data="all"), 2, "run")
    assert train_params(latest, 1, "run", parent="v0")["init_version"] == "v0"


def test_kept_count_trains_on_the_first_k_kept_of_each_round(store_factory, tmp_path):
    """recipe.n_autonomous_kept = K: the learner takes the first K rollouts F keeps in each round
    (commit order), not the ones a last batch added beyond K."""
    from bus.messages import Tag

    s = store_factory()
    send_episode(s.client, synthetic_episode("h0", 10, seed=0, source="human"))
    for rnd in (1, 2):
        for j in range(4):
            eid = f"a{rnd}-{j}"
            send_episode(
                s.client,
                synthetic_episode(eid, 10, seed=10 * rnd + j, source="autonomous", round=rnd),
            )
            label = "failure" if j == 1 else "success"
            s.client.put(
                s.client.keys.tag(eid), Tag(episode_id=eid, label=label, score=0.5, detector="env")
            )
    learner = Learner(s.client, LearnerConfig(work_dir=str(tmp_path / "w")), ExperimentConfig())
    try:

        def selected(**params: str) -> list[str]:
            learner.sync_episodes(
                TrainRequest(
                    request_id="r", policy="dp", round=2, mode="scratch", steps=1, params=params
                )
            )
            return learner.selection

        wait_for(lambda: len(selected(max_round="2")) == 7, 20, "the store indexing the tags")
        assert selected(max_round="2") == ["a1-0", "a1-2", "a1-3", "a2-0", "a2-2", "a2-3", "h0"]
        assert selected(max_round="2", max_autonomous_per_round="2") == [
            "a1-0",
            "a1-2",
            "a2-0",
            "a2-2",
            "h0",
        ]
        assert selected(max_round="2", min_round="2", max_autonomous_per_round="1") == [
            "a2-0",
            "h0",
        ]
    finally:
        learner.hb.stop()
        learner.telemetry.close()


def test_rollouts_without_a_usable_tag_are_counted_and_named(store_factory, tmp_path):
    """Filter F = success leaves out an untagged rollout and an ``error``-tagged one; the
    learner names each in its own list (data.json keeps both; the metrics count them)."""
    from bus.messages import Tag

    s = store_factory()
    send_episode(s.client, synthetic_episode("h0", 10, seed=0, source="human"))
    for eid, label in (("a-ok", "success"), ("a-err", "error"), ("a-none", None)):
        send_episode(s.client, synthetic_episode(eid, 10, seed=3, source="autonomous"))
        if label:
            s.client.put(
                s.client.keys.tag(eid), Tag(episode_id=eid, label=label, score=0.0, detector="env")
            )
    learner = Learner(s.client, LearnerConfig(work_dir=str(tmp_path / "w")), ExperimentConfig())
    try:

        def sync() -> list[str]:
            learner.sync_episodes(TrainRequest(request_id="r", policy="dp", round=1, steps=1))
            return learner.selection

        wait_for(lambda: "a-ok" in sync() and learner.error_skipped, 20, "the tags indexed")
        assert learner.selection == ["a-ok", "h0"]
        assert learner.untagged_skipped == ["a-none"] and learner.error_skipped == ["a-err"]
    finally:
        learner.hb.stop()
        learner.telemetry.close()
