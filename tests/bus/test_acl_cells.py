"""Per-cell identities (``make_fleet_secrets.py --cell``) hold against wildcards (issue 17).

Under cell-0's own credential (user ``actor-cell-0``) against a real router on loopback
(tests/bus/acl_fleet.py): every form of cell-1's keys, episode ids and heartbeat is refused for
put, subscribe, query and queryable, while cell-0's own traffic flows. Ordered as in
test_acl_wildcards.py: once a message sent after the attacks arrives, nothing of them did.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from tests.bus.acl_fleet import (  # noqa: F401 - fleet, undeclare_after: this module's fixtures
    ALL,
    ATTACKER_CELL,
    CELLS,
    TIMEOUT_S,
    VICTIM_CELL,
    K,
    Recorder,
    SecureFleet,
    drain,
    fleet,
    forms,
    undeclare_after,
    wait_for,
    witness_saw,
)
from tests.conftest import REPO

TALLY: dict[str, int] = {}
"""Attacks refused in this module, by kind (its RELIABILITY.md row at the end)."""


CELL_PUTS = [
    K.reset_result(VICTIM_CELL),
    K.cell_status(VICTIM_CELL),
    K.telemetry(VICTIM_CELL, "steps"),
    K.robot_obs(VICTIM_CELL),
    K.robot_actions(VICTIM_CELL),
    K.robot_estop(VICTIM_CELL),
    K.heartbeat("actor", VICTIM_CELL),
    K.heartbeat("robot-driver", VICTIM_CELL),
]
"""What the victim cell publishes: the attacking cell's identity may publish none of it."""
CELL_READS = [
    K.reset_plan(VICTIM_CELL),
    K.robot_obs(VICTIM_CELL),
    K.robot_actions(VICTIM_CELL),
    K.robot_estop(VICTIM_CELL),
]
"""What the victim cell subscribes to: none of it may be handed to the attacking cell."""


def _own(key: str) -> str:
    """The attacking cell's own key of the same kind."""
    return key.replace(f"/{VICTIM_CELL}", f"/{ATTACKER_CELL}")


def test_a_cell_identity_publishes_only_as_its_own_cell(fleet: SecureFleet) -> None:
    """Cell-0's own credential (``--cell cell-0``) puts on every form of cell-1's keys: none
    reaches the router; the same puts on its own cell's keys all do."""
    attacker = fleet.cells[ATTACKER_CELL]
    attacks = sorted({f for key in CELL_PUTS for f in forms(key)})
    for f in attacks:
        attacker.session.put(f, b"cell-attack-put")

    def own_arrived() -> bool:
        for key in CELL_PUTS:
            attacker.session.put(_own(key), f"own|{_own(key)}".encode())
        return all(witness_saw(fleet, "put", f"own|{_own(k)}".encode()) for k in CELL_PUTS)

    wait_for(own_arrived, TIMEOUT_S, "cell-0's puts on its own keys", poll_s=0.1)
    assert not witness_saw(fleet, "put", b"cell-attack-put")
    TALLY["a cell's puts on another cell"] = len(attacks)


def test_a_cell_identity_reads_only_its_own_cell(fleet: SecureFleet) -> None:
    """Cell-0's credential subscribes to every form of cell-1's plan and robot channels; the
    router publishes on them round after round until cell-0 has its own plan: nothing of
    cell-1's was handed to it, and cell-1's own identity gets its plan."""
    attacker, victim = fleet.cells[ATTACKER_CELL], fleet.cells[VICTIM_CELL]
    got, victim_got = Recorder(), Recorder()
    every_form = sorted({f for key in CELL_READS for f in forms(key)})
    for f in every_form:
        fleet.subscribe(attacker, f, got.sample(f))
    fleet.subscribe(attacker, _own(K.reset_plan(VICTIM_CELL)), got.sample("ctl"))
    fleet.subscribe(victim, K.reset_plan(VICTIM_CELL), victim_got.sample("plan"))

    def arrived() -> bool:
        for key in CELL_READS:
            fleet.router.session.put(key, b"cell-1-secret")
        fleet.buses["reset"].session.put(_own(K.reset_plan(VICTIM_CELL)), b"ctl")
        return got.has(lambda x: x[0] == "ctl") and victim_got.has(
            lambda x: x[2] == b"cell-1-secret"
        )

    wait_for(arrived, TIMEOUT_S, "cell-0's own plan and cell-1's plan at cell-1", poll_s=0.1)
    assert not got.has(lambda x: x[2] == b"cell-1-secret")
    TALLY["a cell's subscriptions to another cell"] = len(every_form)


def test_a_cell_identity_sends_only_as_its_own_cell(fleet: SecureFleet) -> None:
    """Cell-0's credential sends ingest queries as cell-1 (and as cells that only look alike:
    ``cell-01``, ``cell-0x``, ``cell``), in every form: none reaches the router; its own cell's
    do (the store then binds the episode to the key's cell)."""
    attacker = fleet.cells[ATTACKER_CELL]
    foreign = [VICTIM_CELL, f"{ATTACKER_CELL}1", f"{ATTACKER_CELL}x", "cell"]
    attacks = sorted(
        {f for c in foreign for f in forms(K.ingest(c, f"{c}-18c0ffee-0123456789ab", 0))}
    )
    for f in attacks:
        attacker.session.get(f, payload=b"cell-attack-ingest", target=ALL, timeout=1)
    own = K.ingest(ATTACKER_CELL, f"{ATTACKER_CELL}-18c0ffee-0123456789ab", 0)
    drain(attacker.session.get(own, payload=b"own-ingest", target=ALL, timeout=5))
    assert witness_saw(fleet, "query", b"own-ingest")
    assert not witness_saw(fleet, "query", b"cell-attack-ingest")
    TALLY["a cell's ingest queries for another cell's ids"] = len(attacks)


def test_a_cell_identity_cannot_answer_for_another_cell(fleet: SecureFleet) -> None:
    """Cell-0's credential declares queryables on every form of cell-1's heartbeat (what
    ``autoil status`` asks a cell): no query for cell-1 reaches them; its own heartbeat answers."""
    attacker = fleet.cells[ATTACKER_CELL]
    rogue = Recorder()
    target = K.heartbeat("actor", VICTIM_CELL)
    attacks = sorted(set(forms(target)))
    for f in attacks:
        fleet.serve(attacker, f, rogue.query(f, b"forged-heartbeat"), complete=True)
    ctl = _own(target)
    fleet.serve(attacker, ctl, lambda q: q.reply(ctl, b"ctl"))
    wait_for(
        lambda: b"ctl" in drain(fleet.router.session.get(ctl, timeout=1)),
        TIMEOUT_S,
        "cell-0's own heartbeat queryable",
    )
    for how in (zenoh.QueryTarget.DEFAULT, ALL):
        assert b"forged-heartbeat" not in drain(
            fleet.buses["operator"].session.get(target, payload=b"probe", target=how, timeout=2)
        )
    assert [k for _, k, _ in rogue.snapshot() if k == target] == []
    TALLY["a cell's queryables for another cell"] = len(attacks)


def test_cell_ids_that_cannot_be_told_apart_are_refused(tmp_path: Path) -> None:
    """``--cell cell-1 --cell cell-1-b``: cell-1's episode ids (``cell-1-...``) would include
    cell-b's, so the router could not keep them apart; refused before a file is written."""
    base = [
        sys.executable,
        str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
        "--out",
        str(tmp_path / "s"),
        "--host",
        "127.0.0.1",
    ]
    for cells, said in ((["cell-1", "cell-1-b"], "rename one"), (["cell/*"], "--cell")):
        bad = subprocess.run(
            [*base, *[a for c in cells for a in ("--cell", c)]], capture_output=True, text=True
        )
        assert bad.returncode == 2 and said in bad.stderr, bad.stderr
    assert not (tmp_path / "s").exists()


def test_zz_record_cell_identity_attacks(record) -> None:
    """Runs last in this module (file order): one RELIABILITY.md row for the attacks above."""
    if not TALLY:
        pytest.skip("the attack tests did not run in this session")
    kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(TALLY.items()))
    record(
        "security",
        "another cell's keys under one cell's own identity (ACL)",
        f"router on the shipped broker_cfg/lan-secure-router.json5 with per-cell users "
        f"(make_fleet_secrets.py --cell: {', '.join('actor-' + c for c in CELLS)}); every form "
        f"of cell-1's keys, episode ids (look-alikes included) and heartbeat under cell-0's "
        f"identity: {kinds}",
        "every attack refused: none reached the router's witness or cell-0's subscribers; "
        "cell-0's own puts and ingest queries and cell-1's plan at cell-1 went through",
        inputs=sum(TALLY.values()),
    )
