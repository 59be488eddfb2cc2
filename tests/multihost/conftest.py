"""Fixtures of the multi-host tests: a namespace LAN that is removed even when a test fails."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.multihost.fleet import Fleet, make_transport
from tests.multihost.netns import NetnsLan, NetnsUnavailable, available, sweep_stale

HOSTS = ("router", "store", "actor-a", "actor-b")
LONG = os.environ.get("AUTOIL_MULTIHOST_LONG") == "1"
"""``make test-multihost`` sets it: the plain-TCP variant and longer runs too."""


def namespace_lan(hosts: tuple[str, ...]) -> Iterator[NetnsLan]:
    """A LAN of ``hosts`` for one test (skipped where namespaces cannot be made), removed after."""
    why = available()
    if why:
        pytest.skip(f"multi-host test {why}")
    sweep_stale()
    try:
        net = NetnsLan.create(hosts)
    except NetnsUnavailable as exc:
        pytest.skip(f"multi-host test: cannot make network namespaces here: {exc}")
    try:
        yield net
    finally:
        net.destroy()


@pytest.fixture
def lan() -> Iterator[NetnsLan]:
    yield from namespace_lan(HOSTS)


def make_fleet(lan: NetnsLan, transport: str, work: Path) -> Fleet:
    return Fleet(lan=lan, transport=make_transport(transport, lan, work / "secrets"), work=work)


@pytest.fixture
def fleet_factory(lan: NetnsLan, tmp_path: Path) -> Iterator:
    fleets: list[Fleet] = []

    def make(transport: str) -> Fleet:
        fleets.append(make_fleet(lan, transport, tmp_path))
        return fleets[-1]

    try:
        yield make
    finally:
        for f in fleets:  # every process ends before its namespace goes
            f.stop()
