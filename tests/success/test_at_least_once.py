"""Tags are at-least-once: a catch-up that no store answered is tried again, and a tag the store
never got is sent again (from the service's memory: the detector does not run twice)."""

from __future__ import annotations

import contextlib
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

from bus.config import BusConfig, free_port
from bus.messages import EpisodeQuery
from bus.session import Bus
from episodes.store_client import list_episodes, send_episode
from episodes.synthetic import synthetic_episode
from replay_store.config import StoreConfig
from replay_store.service import StoreService
from success.config import SuccessConfig
from success.detectors import make_detectors
from success.service import SuccessService
from tests.conftest import wait_for
from tests.replay_store.conftest import wait_for_store


@contextlib.contextmanager
def store_at(root: Path, port: int, fleet: str) -> Iterator[Bus]:
    """A store serving ``root`` on ``port`` (in this process) and a client bus to it."""
    bus = Bus(
        BusConfig(listen=(f"tcp/127.0.0.1:{port}",), fleet=fleet, heartbeat_interval_s=0.2),
        "store",
        "store-0",
    )
    service, stop = StoreService(StoreConfig(root=str(root)), bus), threading.Event()
    service.start()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    client = Bus(
        BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet, query_timeout_s=5.0),
        "test",
        f"client-{port}",
    )
    try:
        wait_for_store(client)
        yield client
    finally:
        client.close()
        stop.set()
        thread.join(timeout=5)
        bus.close()
        service.close()


@contextlib.contextmanager
def success_service(port: int, fleet: str, **cfg: object) -> Iterator[SuccessService]:
    config = SuccessConfig(detectors={"Lift": "env"}, fetch_timeout_s=0.5, **cfg)  # type: ignore[arg-type]
    with Bus(BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet), "success", "s-1") as bus:
        service = SuccessService(config, bus, make_detectors(config))
        service.start()
        try:
            yield service
        finally:
            service.stop()


def untagged(client: Bus) -> list[str]:
    return [r.episode_id for r in list_episodes(client, EpisodeQuery(label="untagged"))]


def listed(client: Bus, ids: list[str]) -> int:
    """How many of ``ids`` the store lists (the record's *present*: counted, not assumed)."""
    have = {r.episode_id for r in list_episodes(client, EpisodeQuery())}
    return sum(i in have for i in ids)


def test_catch_up_no_store_answered_is_tried_again(tmp_path: Path, record) -> None:
    port, fleet, root = free_port(), "alo-1", tmp_path / "store"
    with store_at(root, port, fleet) as client:  # committed while no success service runs
        for i in range(2):
            assert (
                send_episode(client, synthetic_episode(f"early-{i}", 5, seed=i)).status
                == "committed"
            )
    # the service starts while the store is down (killed, restarting): its catch-up fails...
    with success_service(port, fleet, reconcile_every_s=0.0) as service:
        wait_for(lambda: service.catchup_failures >= 1, 30, "a failed catch-up")
        with store_at(root, port, fleet) as client:  # ...and is tried again once a store is back
            wait_for(lambda: not untagged(client), 60, "both episodes tagged", poll_s=0.2)
            present = listed(client, ["early-0", "early-1"])
        assert service.tagged == 2
    record(
        "tagging",
        "success service started while the store was down",
        "2 episodes committed while no success service ran (their announcements heard by "
        "nobody); the service started with the store down, so its catch-up got no answer; "
        "then the store restarted on the same root",
        f"catch-up failed {service.catchup_failures} time(s), was retried until the store "
        "answered, and tagged both episodes",
        acked=2,
        present=present,
    )


def test_a_tag_the_store_lost_is_sent_again(tmp_path: Path, record) -> None:
    port, fleet, a, b = free_port(), "alo-2", tmp_path / "a", tmp_path / "b"
    with store_at(a, port, fleet) as client:
        assert send_episode(client, synthetic_episode("ep-0", 5, seed=1)).status == "committed"
    shutil.copytree(a, b)  # the store as it is before the tag: committed, untagged
    with success_service(port, fleet, reconcile_every_s=0.3) as service:
        with store_at(a, port, fleet) as client:  # the store's listing shows the tag: it got it
            # (not a subscriber of our own: the tag may go out before it is declared; run 68)
            wait_for(lambda: not untagged(client), 60, "the tag", poll_s=0.2)
        assert service.tagged == 1 and service.republished == 0
        # a store that never got the tag (as if it had been put while no store was up): the
        # reconciliation sends the tag this process made, without detecting again
        with store_at(b, port, fleet) as client:
            wait_for(lambda: not untagged(client), 30, "the tag sent again", poll_s=0.2)
            present = listed(client, ["ep-0"])
        assert service.tagged == 1 and service.republished >= 1
    record(
        "tagging",
        "a tag the store never got",
        "an episode tagged on one store; then a store that never received the tag (a copy "
        "of the root from before it) served in its place",
        f"the periodic reconciliation found the episode untagged and sent the tag again "
        f"({service.republished} time(s)) from memory, without running the detector twice",
        acked=1,
        present=present,
    )


def test_lost_commit_announcements_every_episode_is_tagged_and_trained_on(
    tmp_path: Path, record
) -> None:
    """Autonomous rollouts committed while no success service listens (their announcements are
    gone): the learner's selection leaves them out and says so; once the service's catch-up
    has tagged them, the next training uses every one of them."""
    from bus.messages import TrainRequest
    from learner.service import Learner, LearnerConfig
    from learner.train import ExperimentConfig, TrainConfig
    from policies.diffusion.policy import DiffusionConfig
    from tests.learner.test_service import send_demos

    port, fleet = free_port(), "alo-3"
    auto = [f"auto-{i}" for i in range(3)]
    with store_at(tmp_path / "store", port, fleet) as client:
        send_demos(client, "human")
        for i, eid in enumerate(auto):
            ep = synthetic_episode(eid, 40, seed=10 + i, source="autonomous")
            assert send_episode(client, _lift_shaped(ep, i)).status == "committed"
        exp = ExperimentConfig(
            DiffusionConfig(name="alo", down_dims=(8, 16), diffusion_step_embed_dim=8),
            TrainConfig(steps=2, batch_size=4, lr_warmup_steps=1, log_every=1),
        )
        learner = Learner(client, LearnerConfig(node_id="l-alo", work_dir=str(tmp_path / "l")), exp)
        try:
            first = learner.run_request(TrainRequest(request_id="r-1", policy="alo", round=1))
            assert first.ok and first.metrics["data/autonomous_episodes"] == 0
            assert first.metrics["data/untagged_skipped"] == 3 and learner.untagged_skipped == auto
            with success_service(port, fleet):  # its start-up catch-up tags all three
                wait_for(lambda: not untagged(client), 60, "every rollout tagged", poll_s=0.2)
            second = learner.run_request(TrainRequest(request_id="r-2", policy="alo", round=1))
            assert second.ok and second.metrics["data/untagged_skipped"] == 0
            assert second.metrics["data/autonomous_episodes"] == 3
            assert set(auto) <= set(learner.selection)
            record(
                "tagging",
                "commit announcements lost before training",
                "2 human demos and 3 successful autonomous rollouts committed while no "
                "success service listened; the learner trained (filter F = success), then "
                "the success service started, then the learner trained again",
                "the first training left the 3 untagged rollouts out and said so "
                "(data/untagged_skipped = 3, listed in data.json); the service's start-up "
                "catch-up tagged all 3; the second training used all 3",
                acked=3,
                present=listed(client, auto),
            )
        finally:
            learner.hb.stop()
            learner.telemetry.close()


def test_a_transient_read_error_while_tagging_is_retried_and_trained_on(
    tmp_path: Path, monkeypatch, record
) -> None:
    """EIO on the store's reads of one rollout while the success service fetches it: the
    service tries again (its own tries, then deferred to its reconciliation) and tags it with
    its real label, never ``error``; the learner's selection then holds all three rollouts
    (before issue 39 one EIO left it tagged ``error`` for good, silently out of training)."""
    from bus.messages import TrainRequest
    from learner.service import Learner, LearnerConfig
    from learner.train import ExperimentConfig, TrainConfig
    from policies.diffusion.policy import DiffusionConfig
    from replay_store.config import Layout
    from tests.learner.test_service import send_demos
    from tests.replay_store.test_durability import FlakyOpen

    port, fleet, root = free_port(), "alo-4", tmp_path / "store"
    auto = [f"auto-{i}" for i in range(3)]
    with store_at(root, port, fleet) as client:
        send_demos(client, "human")
        for i, eid in enumerate(auto):
            ep = synthetic_episode(eid, 40, seed=10 + i, source="autonomous")
            assert send_episode(client, _lift_shaped(ep, i)).status == "committed"
        # 3 failed reads: both of the tagger's tries of one job, then one try after deferral
        flaky = FlakyOpen(monkeypatch, Layout(root).episode("Lift", "auto-1"), failures=3)
        with success_service(
            port, fleet, fetch_attempts=2, fetch_backoff_s=0.05, reconcile_every_s=0.3
        ) as service:
            wait_for(lambda: not untagged(client), 30, "every rollout tagged", poll_s=0.2)
            assert flaky.left == 0 and flaky.attempts >= 4
            # one tag per episode (2 demos, 3 rollouts), none of them error (it counts those)
            assert service.deferrals >= 1 and service.errors == 0 and service.tagged == 5
        rows = list_episodes(client, EpisodeQuery(source="autonomous"))
        assert {r.episode_id: r.label for r in rows} == dict.fromkeys(auto, "success")
        exp = ExperimentConfig(
            DiffusionConfig(name="eio", down_dims=(8, 16), diffusion_step_embed_dim=8),
            TrainConfig(steps=2, batch_size=4, lr_warmup_steps=1, log_every=1),
        )
        learner = Learner(client, LearnerConfig(node_id="l-eio", work_dir=str(tmp_path / "l")), exp)
        try:
            res = learner.run_request(TrainRequest(request_id="r-1", policy="eio", round=1))
            assert res.ok and res.metrics["data/autonomous_episodes"] == 3
            assert res.metrics["data/untagged_skipped"] == 0
            assert res.metrics["data/error_skipped"] == 0
            assert set(auto) <= set(learner.selection)
            record(
                "tagging",
                "transient read error (EIO) while tagging",
                "3 successful autonomous rollouts committed; the store's reads of one of them "
                "failed with EIO 3 times while the success service fetched it (it tries 2 "
                "times per job, then defers the episode to its reconciliation); then the "
                "learner trained (filter F = success)",
                f"the service retried the read ({flaky.attempts} reads, deferred "
                f"{service.deferrals} time(s)) and tagged it success, no error tag; the "
                "training used all 3 rollouts (untagged_skipped = error_skipped = 0)",
                acked=3,
                present=listed(client, auto),
            )
        finally:
            learner.hb.stop()
            learner.telemetry.close()


def _lift_shaped(ep, i: int):
    """``send_demos``'s Lift shape, autonomous, with the simulator's success (what the env
    detector reads)."""
    from dataclasses import replace

    from tests.learner.test_service import lift_shaped

    shaped = lift_shaped(ep, i)
    return replace(shaped, meta=replace(shaped.meta, env_success=True))
