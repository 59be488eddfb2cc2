"""A read that failed is not a verdict: the success service retries it (bounded, with backoff)
and never tags it ``error``; its catch-up pages the shrinking untagged set by the store's
cursor; an ``error`` tag is re-detected a bounded number of times.

The service here is built but not started (no worker thread): each test runs its passes
(``backfill``) itself, against a real store on loopback Zenoh."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

from bus.config import BusConfig, free_port
from bus.messages import EpisodeQuery, Tag
from bus.session import Bus
from episodes.store_client import list_episodes, send_episode
from episodes.synthetic import synthetic_episode
from replay_store.config import Layout
from success.config import SuccessConfig
from success.detectors import make_detectors
from success.service import SuccessService
from tests.conftest import wait_for
from tests.replay_store.test_durability import FlakyOpen
from tests.success.test_at_least_once import store_at, untagged


@contextlib.contextmanager
def idle_service(port: int, fleet: str, **cfg: object) -> Iterator[SuccessService]:
    """A success service that is built but not started: the test drives its passes."""
    settings: dict[str, object] = {
        "detectors": {"Lift": "env"},
        "fetch_timeout_s": 2.0,
        "fetch_backoff_s": 0.02,
        "backfill_on_start": False,
        "reconcile_every_s": 0.0,
    }
    config = SuccessConfig(**(settings | cfg))  # type: ignore[arg-type]
    with Bus(BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet), "success", "s-r") as bus:
        service = SuccessService(config, bus, make_detectors(config))
        try:
            yield service
        finally:
            service.telemetry.close()


def commit(client: Bus, ids: list[str], seed0: int = 0) -> dict[str, str]:
    """Commit synthetic Lift episodes; {id: the label the env detector gives it}."""
    truth = {}
    for i, eid in enumerate(ids):
        ep = synthetic_episode(eid, 5, seed=seed0 + i)
        assert send_episode(client, ep).status == "committed"
        truth[eid] = "success" if ep.meta.env_success else "failure"
    return truth


def labels(client: Bus) -> dict[str, str | None]:
    return {r.episode_id: r.label for r in list_episodes(client, EpisodeQuery())}


def test_catch_up_over_a_shrinking_untagged_set_tags_every_episode_in_one_pass(
    tmp_path: Path, monkeypatch
) -> None:
    """Pages of 2; before each page the store has recorded the tags already sent (a fast
    store): with offset paging the pass skipped as many untagged episodes as it had tagged."""
    port, fleet = free_port(), "rt-page"
    with store_at(tmp_path / "store", port, fleet) as client:
        ids = [f"pg-{i}" for i in range(7)]
        truth = commit(client, ids)
        with idle_service(port, fleet, catchup_page_rows=2) as service:
            real = service.bus.query

            def query_once_recorded(key, msg, *args, **kwargs):
                if isinstance(msg, EpisodeQuery):
                    sent = set(service._recent)
                    wait_for(lambda: not sent & set(untagged(client)), 10, "the tags recorded")
                return real(key, msg, *args, **kwargs)

            monkeypatch.setattr(service.bus, "query", query_once_recorded)
            assert service.backfill() == 7  # one pass
            assert service.tagged == 7 and set(service._recent) == set(ids)
        wait_for(lambda: labels(client) == truth, 10, "every episode with its label")


def test_a_read_that_keeps_failing_is_deferred_then_tagged_not_tagged_error(
    tmp_path: Path, monkeypatch
) -> None:
    port, fleet, root = free_port(), "rt-defer", tmp_path / "store"
    with store_at(root, port, fleet) as client:
        truth = commit(client, ["eio-0", "ok-0"], seed0=1)
        flaky = FlakyOpen(monkeypatch, Layout(root).episode("Lift", "eio-0"), failures=None)
        with idle_service(port, fleet, fetch_attempts=2, fetch_backoff_s=0.5) as service:
            assert service.backfill() == 2
            assert flaky.attempts == 2  # the tagger's own tries, then no tag
            assert service.errors == 0 and service.retries.deferred == ["eio-0"]
            service.backfill()  # at once: its backoff (0.5 s) has not run out, nothing is read
            assert flaky.attempts == 2
            wait_for(lambda: labels(client)["ok-0"] == truth["ok-0"], 10, "ok-0's tag")
            assert labels(client)["eio-0"] is None  # untagged: a later pass tries it again
            monkeypatch.undo()  # the disk is well again

            def tagged_once_due() -> bool:
                service.backfill()
                return not service.retries.deferred

            wait_for(tagged_once_due, 10, "the deferred episode tried again")
            wait_for(lambda: labels(client) == truth, 10, "eio-0 tagged with its real label")
            assert service.errors == 0 and service.deferrals == 1


def test_an_error_tag_is_detected_again_a_bounded_number_of_times(
    tmp_path: Path, monkeypatch
) -> None:
    """An ``error`` tag from an older run (its read failed) gets the real label; a file that
    no longer matches its sha256 stays ``error`` and is fetched 1 + error_retries times."""
    port, fleet, root = free_port(), "rt-error", tmp_path / "store"
    with store_at(root, port, fleet) as client:
        truth = commit(client, ["old-err", "poison"], seed0=1)
        client.put(
            client.keys.tag("old-err"),
            Tag(
                episode_id="old-err",
                label="error",
                score=0.0,
                detector="env",
                reason="cannot fetch the episode: RemoteError: io: injected",
            ),
        )
        wait_for(lambda: labels(client)["old-err"] == "error", 10, "the old error tag")
        path = Layout(root).episode("Lift", "poison")
        path.write_bytes(b"\0" * path.stat().st_size)  # same size, wrong bytes
        opens = FlakyOpen(monkeypatch, path, failures=0)  # counts the store's reads
        with idle_service(port, fleet, error_retries=2, retry_max_backoff_s=0.05) as service:

            def settled() -> bool:
                service.backfill()
                got = labels(client)
                return got["old-err"] == truth["old-err"] and got["poison"] == "error"

            wait_for(settled, 10, "old-err re-detected, poison tagged error")
            wait_for(lambda: (service.backfill(), opens.attempts)[1] >= 3, 10, "2 re-detections")
            deadline = time.monotonic() + 0.5  # ten times the longest backoff: more passes
            while time.monotonic() < deadline:
                service.backfill()
            assert opens.attempts == 3  # 1 + error_retries, then left tagged error
            assert service.redetected == 1
