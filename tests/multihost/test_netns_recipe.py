"""The recipe across hosts: router, a services host (store, success, learner) and the conductor
with its cells on an actor host, each its own network namespace; ``autoil run --connect``
drives the remote services over the router. Toy size (tests/recipe/tiny_recipe.toml)."""

from __future__ import annotations

import json

import pytest

from tests.conftest import REPO
from tests.multihost.conftest import LONG
from tests.multihost.fleet import Fleet, autoil

TINY = REPO / "tests" / "recipe" / "tiny_recipe.toml"


@pytest.mark.multihost
@pytest.mark.skipif(not LONG, reason="~3 min: make test-multihost (AUTOIL_MULTIHOST_LONG=1)")
def test_tiny_recipe_across_hosts(fleet_factory) -> None:
    fleet: Fleet = fleet_factory("tcp")
    fleet.start_services(success=True)
    t = fleet.transport
    fleet.start("learner", fleet.lan["store"],
                autoil("learner", "--config", str(TINY), "--work-dir", str(fleet.work / "learner"),
                       *t.client_flags("learner")), "serving")  # fmt: skip
    flags = t.client_flags("actor")  # ["--config", lan-client.json5, "--connect", tcp/ROUTER]
    zcfg, endpoint = flags[flags.index("--config") + 1], flags[flags.index("--connect") + 1]
    out = fleet.work / "run"
    run = fleet.start("run", fleet.lan["actor-a"],
                      autoil("run", str(TINY), "--out", str(out), "--connect", endpoint,
                             "--zenoh-config", zcfg))  # fmt: skip
    assert run.wait(timeout=600) == 0, fleet.tail("run", 6000)
    rep = json.loads((out / "report.json").read_text())
    assert [p["round"] for p in rep["policies"]] == [0, 1]
    assert all(p["evaluation"]["trials"] == 2 for p in rep["policies"])
    assert rep["policies"][1]["data"]["autonomous"] == 2
    assert not (out / "store").exists()  # the store ran on the other host
