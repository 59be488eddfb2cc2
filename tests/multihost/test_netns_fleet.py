"""Across hosts: router, store (+ success) and two actor hosts, each its own network namespace
and address; one actor host's cable is pulled for 12 s (20 s in the long variant) mid-collection
and plugged back in.
Every episode each actor reported is then in the store exactly once, readable and tagged.

Needs root (skips otherwise). ``make test`` runs the TLS + password + access-control fleet;
``make test-multihost`` (AUTOIL_MULTIHOST_LONG=1) adds the plain-TCP fleet and longer runs.
"""

from __future__ import annotations

import collections
import time

import pytest

from tests.multihost.conftest import LONG
from tests.multihost.fleet import Fleet, actor_collector, store_listing, store_verify

CUT_S = 20.0 if LONG else 12.0
"""Longer than Zenoh's 10 s lease either way: the sessions really drop and reconnect."""
HORIZON = 30
"""Steps per episode (the scripted operator needs ~70 to lift): what is checked is delivery
across the cut, and short episodes keep several of them in flight during it for less CPU."""


def _start_actor(fleet: Fleet, host: str, cell: str, episodes: int, seed: int) -> None:
    """``fleet.start_collector(host, cell, ...)`` with episodes of ``HORIZON`` steps."""
    flags = [*fleet.transport.cell_flags(cell), "--set", f"actor.horizon={HORIZON}"]
    argv = actor_collector(cell, episodes, seed, fleet.work / f"spool-{cell}", flags)
    fleet.start(cell, fleet.lan[host], argv)


def _wait_episodes(fleet: Fleet, cell: str, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while len(fleet.episodes_reported(cell)) < n:
        assert fleet.procs[cell].poll() is None, fleet.tail(cell)
        assert time.monotonic() < deadline, f"{cell} collected too slowly:\n{fleet.tail(cell)}"
        time.sleep(0.2)


@pytest.mark.multihost
@pytest.mark.parametrize(
    "transport",
    [
        "tls",
        pytest.param(
            "tcp",
            marks=pytest.mark.skipif(
                not LONG, reason="plain-TCP variant: make test-multihost (AUTOIL_MULTIHOST_LONG=1)"
            ),
        ),
    ],
)
def test_cut_actor_link_loses_no_episode(fleet_factory, transport: str) -> None:
    fleet: Fleet = fleet_factory(transport)
    root = fleet.start_services(success=True)
    # cell-b: 2 episodes before the cut, several during it (~1.5-2 s each), any rest after it
    n_a, n_b = (12, 40) if LONG else (2, 8)
    _start_actor(fleet, "actor-a", "cell-a", n_a, seed=0)
    _start_actor(fleet, "actor-b", "cell-b", n_b, seed=1000)

    _wait_episodes(fleet, "cell-b", 2, timeout_s=90)
    cut_at = len(fleet.episodes_reported("cell-b"))
    fleet.lan["actor-b"].cut()
    time.sleep(CUT_S)
    during = len(fleet.episodes_reported("cell-b")) - cut_at
    fleet.lan["actor-b"].restore()

    for cell in ("cell-a", "cell-b"):
        rc = fleet.procs[cell].wait(timeout=150)
        assert rc == 0, f"{cell} exited {rc}:\n{fleet.tail(cell)}"
        assert "all delivered" in fleet.tail(cell, 400)
    assert during > 0, "the actor's control loop stopped while its link was down"

    reported = {c: fleet.episodes_reported(c) for c in ("cell-a", "cell-b")}
    assert [len(v) for v in reported.values()] == [n_a, n_b]
    want = {e for ids in reported.values() for e in ids}
    deadline = time.monotonic() + 30
    while True:  # the last tags may still be on their way
        listing = store_listing(root)
        tagged = {e["episode_id"] for e in listing if e.get("latest_tag")}
        if tagged >= want or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    counts = collections.Counter(e["episode_id"] for e in listing)
    assert set(counts) == want, f"missing {want - set(counts)}, extra {set(counts) - want}"
    assert max(counts.values()) == 1
    files = list((root / "episodes").rglob("*.mcap"))
    assert sorted(f.stem for f in files) == sorted(want)
    assert not list(root.rglob("*.partial"))
    assert f"{len(want)} episode(s), 0 problem(s)" in store_verify(root)
    assert tagged >= want, f"untagged: {want - tagged}\n{fleet.tail('success')}"
    assert {e["cell"] for e in listing} == {"cell-a", "cell-b"}
