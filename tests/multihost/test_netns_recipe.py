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
@pytest.mark.parametrize("transport", ["tls", "tcp"])
def test_tiny_recipe_across_hosts(fleet_factory, transport: str) -> None:
    fleet: Fleet = fleet_factory(transport)
    fleet.start_services(success=True)
    t = fleet.transport
    # a secure fleet requires signed checkpoints: the key make_fleet_secrets.py made
    sign = (
        ["--set", f'learner.signing_key="{fleet.work / "secrets" / "checkpoint-signing.key"}"']
        if transport == "tls"
        else []
    )
    # one learner per policy the recipe trains: A (pi_0, [policy]) and B ([policy_b], rounds
    # >= 1); the conductor checks both are there before its first stage
    for name, variant in (("learner", []), ("learner-b", ["--variant", "b", "--id", "learner-b"])):
        fleet.start(
            name,
            fleet.lan["store"],
            autoil(
                "learner",
                "--config",
                str(TINY),
                *variant,
                "--work-dir",
                str(fleet.work / name),
                *t.client_flags("learner"),
                *sign,
            ),
            "serving",
        )
    if transport == "tls":  # one identity per role: cells actor, reset service reset, us operator
        bus = ["--fleet-secrets", str(fleet.work / "secrets")]
        router = f"tls/{fleet.lan['router'].ip}:7447"
    else:
        flags = t.client_flags("actor")  # ["--config", lan-client.json5, "--connect", ENDPOINT]
        bus = ["--zenoh-config", flags[flags.index("--config") + 1]]
        router = flags[flags.index("--connect") + 1]
    out = fleet.work / "run"
    run = fleet.start(
        "run",
        fleet.lan["actor-a"],
        autoil("run", str(TINY), "--out", str(out), "--connect", router, *bus),
    )
    assert run.wait(timeout=600) == 0, fleet.tail("run", 6000)
    rep = json.loads((out / "report.json").read_text())
    assert [p["round"] for p in rep["policies"]] == [0, 1]
    assert all(p["evaluation"]["trials"] == 2 for p in rep["policies"])
    assert rep["policies"][1]["data"]["autonomous"] == 2
    assert not (out / "store").exists()  # the store ran on the other host
