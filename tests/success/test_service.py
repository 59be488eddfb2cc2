"""The success service on a real bus: subprocesses end to end, error tags, alarms, status."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

from bus.config import BusConfig
from bus.messages import EpisodeCommitted, EpisodeQuery, StationarityAlarm, Tag
from bus.session import Bus
from episodes.format import read_episode
from episodes.store_client import list_episodes, send_episode
from episodes.synthetic import synthetic_episode
from success.config import StationarityConfig, SuccessConfig
from success.detectors import make_detectors
from success.service import SuccessService
from success.status_cmd import collect
from success.status_cmd import main as status_main
from tests.conftest import free_port
from tests.replay_store.conftest import wait_for_store


def wait_until(predicate, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_store_and_success_subprocesses_tag_episodes(
    procs,
    tmp_path: Path,
    lift_files: list[Path],
) -> None:
    port, fleet = free_port(), "succ-e2e"
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.start(
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(tmp_path / "store"),
        "--listen",
        endpoint,
        "--fleet",
        fleet,
        wait_for="serving",
    )
    procs.start(
        "-m",
        "autoil.cli",
        "success",
        "--connect",
        endpoint,
        "--fleet",
        fleet,
        "--detector",
        "Lift=pixel",
        "--set",
        "bus.heartbeat_interval_s=0.2",
        wait_for="tagging",
        timeout_s=30,
    )
    tags: list[Tag] = []
    with Bus(BusConfig(connect=(endpoint,), fleet=fleet, query_timeout_s=5.0), "test", "t") as bus:
        bus.subscribe(bus.keys.tags_all(), Tag, lambda _k, t: tags.append(t))
        wait_for_store(bus)
        wait_until(lambda: ("success", "success-0") in bus.alive())
        episode = read_episode(lift_files[1])
        assert send_episode(bus, episode).status == "committed"
        wait_until(lambda: any(t.episode_id == episode.meta.episode_id for t in tags))
        (tag,) = [t for t in tags if t.episode_id == episode.meta.episode_id]
        assert tag.detector == "pixel" and tag.label in ("success", "failure")
        assert tag.cell == episode.meta.cell and 0.0 <= tag.latency_s < 10.0

        def indexed_label() -> str | None:
            rows = list_episodes(bus, EpisodeQuery(task="Lift"))
            return rows[0].label if rows else None

        wait_until(lambda: indexed_label() == tag.label)  # the store's index has the tag

        # an id the store never committed, and a committed file corrupted on disk
        ghost = dataclasses.replace(episode.meta, episode_id="ghost-1")
        bus.put(
            bus.keys.committed("ghost-1"),
            EpisodeCommitted(meta=ghost, size_bytes=1, sha256="0" * 64, committed_unix_ns=1),
        )
        path = next((tmp_path / "store" / "episodes").rglob("*.mcap"))
        path.write_bytes(b"garbage!" * (path.stat().st_size // 8 + 1))
        bus.put(
            bus.keys.committed(episode.meta.episode_id),
            EpisodeCommitted(
                meta=episode.meta, size_bytes=1, sha256="0" * 64, committed_unix_ns=time.time_ns()
            ),
        )
        wait_until(lambda: sum(t.label == "error" for t in tags) == 2)
        reasons = " | ".join(t.reason for t in tags if t.label == "error")
        assert "not_found" in reasons and "cannot fetch" in reasons
        assert ("success", "success-0") in bus.alive()  # still serving
        assert send_episode(bus, read_episode(lift_files[2])).status == "committed"
        wait_until(
            lambda: any(t.episode_id == read_episode(lift_files[2]).meta.episode_id for t in tags)
        )


def test_injected_drop_raises_an_alarm_on_the_bus(store_factory, capsys) -> None:
    s = store_factory()
    cfg = SuccessConfig(
        detectors={"Lift": "env"},
        backfill_on_start=False,
        stationarity=StationarityConfig(window=10, min_count=6, publish_every_s=0.2),
    )
    bus_cfg = BusConfig(connect=(f"tcp/127.0.0.1:{s.port}",), fleet=s.client.cfg.fleet)
    alarms: list[StationarityAlarm] = []
    s.client.subscribe(
        s.client.keys.success_alarms_all(), StationarityAlarm, lambda _k, a: alarms.append(a)
    )
    tags: list[Tag] = []
    s.client.subscribe(s.client.keys.tags_all(), Tag, lambda _k, t: tags.append(t))
    with Bus(bus_cfg, "success", "success-0") as bus:
        service = SuccessService(cfg, bus, make_detectors(cfg))
        service.start()
        stop = threading.Event()
        main_loop = threading.Thread(target=service.run, args=(stop,), daemon=True)
        main_loop.start()
        time.sleep(0.3)
        outcomes = [True] * 10 + [True, False, False, False, False, False, True, False]
        for i, ok in enumerate(outcomes):
            ep = synthetic_episode(f"drop-{i}", 5, seed=i, policy_version="v7")
            ep = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, env_success=ok))
            assert send_episode(s.client, ep).status == "committed"
        wait_until(lambda: len(tags) == len(outcomes))
        wait_until(lambda: len(alarms) == 2)
        assert {(a.scope, a.state, a.policy_version) for a in alarms} == {
            ("cell", "raised", "v7"),
            ("policy", "raised", "v7"),
        }
        (status,) = collect(s.client, 2.0)
        assert status.tagged == len(outcomes) and len(status.alarms) == 2
        assert any(r.scope == "policy" and r.n == 10 for r in status.rates)
        from autoil.commands.status import main as fleet_status

        capsys.readouterr()
        assert (
            fleet_status(
                ["--json", "--connect", f"tcp/127.0.0.1:{s.port}", "--fleet", s.client.cfg.fleet]
            )
            == 0
        )
        members = json.loads(capsys.readouterr().out)
        (success,) = [m for m in members if m["role"] == "success"]
        assert len(success["alarms"]) == 2  # `autoil status` shows the drift alarms
        stop.set()
        main_loop.join(timeout=5)
    assert (
        status_main(
            [
                "--connect",
                f"tcp/127.0.0.1:{s.port}",
                "--fleet",
                s.client.cfg.fleet,
                "--wait",
                "0.2",
                "--timeout",
                "0.5",
            ]
        )
        == 1
    )


def test_episodes_committed_before_start_are_caught_up(store_factory) -> None:
    s = store_factory()
    for i in range(3):
        ack = send_episode(s.client, synthetic_episode(f"early-{i}", 5, seed=i))
        assert ack.status == "committed"
    tags: list[Tag] = []
    s.client.subscribe(s.client.keys.tags_all(), Tag, lambda _k, t: tags.append(t))
    cfg = SuccessConfig(detectors={"Lift": "env"})
    bus_cfg = BusConfig(connect=(f"tcp/127.0.0.1:{s.port}",), fleet=s.client.cfg.fleet)
    with Bus(bus_cfg, "success", "success-1") as bus:
        service = SuccessService(cfg, bus, make_detectors(cfg))
        service.start()
        wait_until(lambda: len(tags) == 3)
        service.stop()
    assert sorted(t.episode_id for t in tags) == ["early-0", "early-1", "early-2"]
    assert [t.label for t in sorted(tags, key=lambda t: t.episode_id)] == [
        "failure",
        "success",
        "failure",
    ]  # synthetic env_success = seed % 2
