"""The shipped secure router config holds against wildcards (issue 17).

Tried as an attacker with each role's credentials against a real router on loopback
(tests/bus/acl_fleet.py): every privileged key and its wildcard forms (``*``, ``**``, ``$*``
prefixes) for put, subscribe, query and queryable are refused, while each role's own traffic
still flows. "Not delivered" is shown by ordering: after the attacks the same session sends a
message it may send, and once that arrives (at the router's witness, which sees everything the
router let in) nothing of the attack may have arrived before it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from tests.bus.acl_fleet import (  # noqa: F401 - fleet, undeclare_after: this module's fixtures
    ALL,
    ATTACKER_CELL,
    FLEET,
    PUT,
    QUERY,
    RECEIVE,
    ROLES,
    SERVE,
    TIMEOUT_S,
    VICTIM_CELL,
    K,
    Recorder,
    SecureFleet,
    attack_forms,
    ctl_key,
    drain,
    fleet,
    forms,
    undeclare_after,
    wait_for,
    witness_saw,
)
from tests.conftest import REPO

TALLY: dict[str, int] = {}
"""Attacks refused so far in this session, by kind (the RELIABILITY.md row at the end)."""


# --- the attacks of the issue, against real victims -------------------------------------------


def test_rogue_queryable_on_autoil_never_gets_an_ingest_query(fleet: SecureFleet) -> None:
    """An actor's queryables on ``autoil/**`` and the store's subtree never see another actor's
    ingest query; the store (its legitimate queryable) answers it."""
    attacker, store = fleet.buses["actor"], fleet.buses["store"]
    rogue, real = Recorder(), Recorder()
    for f in (
        "autoil/**",
        f"autoil/{FLEET}/**",
        f"autoil/{FLEET}/store/**",
        K.ingest_all(),
        "autoil/*/store/ingest/**",
    ):
        fleet.serve(attacker, f, rogue.query(f, b"forged-committed"), complete=True)
    fleet.serve(store, K.ingest_all(), real.query("store", b"ack"), complete=False)
    attacker_ctl = ctl_key("actor", "rogue-ctl")
    fleet.serve(attacker, attacker_ctl, rogue.query("ctl", b"ctl"))
    # declarations of one session are applied in order: once the later one answers, the rogue
    # ones have been dealt with by the router
    wait_for(
        lambda: b"ctl" in drain(fleet.router.session.get(attacker_ctl, timeout=1)),
        TIMEOUT_S,
        "the attacker's own heartbeat queryable",
    )
    for target in (zenoh.QueryTarget.DEFAULT, ALL):
        key = K.ingest(VICTIM_CELL, f"{VICTIM_CELL}-victim", 0)
        got = drain(fleet.victim.session.get(key, payload=b"chunk", target=target, timeout=5))
        # the query is final: every queryable it was routed to has had it (and let it go)
        # (the attacker's session hands its own heartbeat query to every local match: ignored)
        assert [x for x in rogue.snapshot() if "/store/" in x[1]] == [], target
        assert got == [b"ack"], target
    assert {k for _, k, _ in real.snapshot()} == {K.ingest(VICTIM_CELL, f"{VICTIM_CELL}-victim", 0)}
    TALLY["rogue ingest queryables"] = 5


def test_wildcard_queries_never_reach_the_checkpoint_upload(fleet: SecureFleet) -> None:
    """An actor's queries on ``store/checkpoints/*`` (and wider, and ``p$*``) never reach the
    store's upload queryable; the learner's upload does."""
    attacker, store, learner = fleet.buses["actor"], fleet.buses["store"], fleet.buses["learner"]
    upload = Recorder()
    fleet.serve(store, K.store_checkpoints("put"), upload.query("up", b"stored"))
    fleet.serve(store, K.store_checkpoints("list"), upload.query("list", b"listing"))
    wait_for(
        lambda: (
            drain(fleet.router.session.get(K.store_checkpoints("list"), timeout=1)) == [b"listing"]
        ),
        TIMEOUT_S,
        "the store's listing queryable",
    )
    for f in forms(K.store_checkpoints("put")):
        attacker.session.get(f, payload=b"attack-upload", target=ALL, timeout=1)
    # the actor's own checkpoint listing, sent after the attacks on the same session: once the
    # store has answered it, the store has had whatever of the attacks the router let through
    assert drain(
        attacker.session.get(
            K.store_checkpoints("list"), payload=b"ctl-list", target=ALL, timeout=5
        )
    ) == [b"listing"]
    assert witness_saw(fleet, "query", b"ctl-list")
    assert {p for t, _, p in upload.snapshot() if t == "up"} == set()
    wait_for(
        lambda: (
            drain(learner.session.get(K.store_checkpoints("put"), payload=b"legit", timeout=2))
            == [b"stored"]
        ),
        TIMEOUT_S,
        "the learner's upload",
    )
    assert {p for t, _, p in upload.snapshot() if t == "up"} == {b"legit"}
    assert not witness_saw(fleet, "query", b"attack-upload")
    TALLY["checkpoint-upload queries"] = len(forms(K.store_checkpoints("put")))


def test_wildcard_puts_never_reach_other_cells(fleet: SecureFleet) -> None:
    """An actor's puts on ``autoil/F/**`` and ``*``/``$*`` forms of the victim cell's plan and
    checkpoint keys reach neither the victim's subscribers nor the router; the reset service's
    plan and the learner's announcement do reach the victim."""
    attacker, victim = fleet.buses["actor"], fleet.victim
    got = Recorder()
    for key in (K.checkpoint("dp"), K.reset_plan(VICTIM_CELL)):
        fleet.subscribe(victim, key, got.sample(key))
    attacks = sorted({*forms(K.checkpoint("dp")), *forms(K.reset_plan(VICTIM_CELL))})
    ctl = ctl_key("actor", "put-ctl")
    for f in attacks:
        attacker.session.put(f, b"attack-put")
    attacker.session.put(ctl, b"ctl-put")
    wait_for(lambda: witness_saw(fleet, "put", b"ctl-put"), TIMEOUT_S, "the actor's heartbeat")
    assert not witness_saw(fleet, "put", b"attack-put")

    def legit() -> bool:
        fleet.buses["reset"].session.put(K.reset_plan(VICTIM_CELL), b"plan")
        fleet.buses["learner"].session.put(K.checkpoint("dp"), b"announce")
        return {p for _, _, p in got.snapshot()} >= {b"plan", b"announce"}

    wait_for(legit, TIMEOUT_S, "the plan and the announcement at the victim", poll_s=0.1)
    assert b"attack-put" not in {p for _, _, p in got.snapshot()}
    TALLY["puts on another cell"] = len(attacks)


# --- every role x privileged key x wildcard form ----------------------------------------------


@pytest.mark.parametrize("role", ROLES)
def test_puts_refused(fleet: SecureFleet, role: str) -> None:
    bus = fleet.buses[role]
    attacks = attack_forms(PUT, role)
    assert len(attacks) > 20
    for _key, f in attacks:
        bus.session.put(f, f"attack-put|{role}|{f}".encode())
    bus.session.put(ctl_key(role, "put-ctl"), f"ctl-put|{role}".encode())
    wait_for(
        lambda: witness_saw(fleet, "put", f"ctl-put|{role}".encode()),
        TIMEOUT_S,
        f"{role}'s own heartbeat at the router",
    )
    leaked = [
        p
        for t, _, p in fleet.witness.snapshot()
        if t == "put" and p.startswith(f"attack-put|{role}|".encode())
    ]
    assert leaked == []
    TALLY["puts"] = TALLY.get("puts", 0) + len(attacks)


@pytest.mark.parametrize("role", ROLES)
def test_queries_refused(fleet: SecureFleet, role: str) -> None:
    bus = fleet.buses[role]
    attacks = attack_forms(QUERY, role)
    assert len(attacks) > 20
    for _key, f in attacks:
        bus.session.get(f, payload=f"attack-q|{role}|{f}".encode(), target=ALL, timeout=1)
    ctl = f"ctl-q|{role}".encode()
    drain(bus.session.get(ctl_key(role, "q-ctl"), payload=ctl, target=ALL, timeout=5))
    assert witness_saw(fleet, "query", ctl)
    leaked = [
        p
        for t, _, p in fleet.witness.snapshot()
        if t == "query" and p.startswith(f"attack-q|{role}|".encode())
    ]
    assert leaked == []
    TALLY["queries"] = TALLY.get("queries", 0) + len(attacks)


@pytest.mark.parametrize("role", ROLES)
def test_queryables_refused(fleet: SecureFleet, role: str) -> None:
    """Queryables of ``role`` on keys it does not serve (every form) never get a query."""
    bus = fleet.buses[role]
    rogue = Recorder()
    attacks = sorted({f for key, owners in SERVE.items() if role not in owners for f in forms(key)})
    assert len(attacks) > 20
    for f in attacks:
        fleet.serve(bus, f, rogue.query(f), complete=True)
    ctl = ctl_key(role, "serve-ctl")
    fleet.serve(bus, ctl, lambda q: q.reply(ctl, b"ctl"))
    wait_for(
        lambda: b"ctl" in drain(fleet.router.session.get(ctl, timeout=1)),
        TIMEOUT_S,
        f"{role}'s own heartbeat queryable",
    )
    for key, owners in SERVE.items():
        if role not in owners:
            for target in (zenoh.QueryTarget.DEFAULT, ALL):
                drain(fleet.router.session.get(key, payload=b"probe", target=target, timeout=2))
    reached = sorted({k for _, k, _ in rogue.snapshot() if k in SERVE and role not in SERVE[k]})
    assert reached == []
    TALLY["queryables"] = TALLY.get("queryables", 0) + len(attacks)


def test_subscribers_get_only_what_their_role_may_read(fleet: SecureFleet) -> None:
    """Every role subscribes to every form of every privileged key; the router publishes on all
    of them, round after round, until every role has been handed all it may read and, last, its
    control sample; nothing else may have been handed to it in any of those rounds."""
    recorders = {role: Recorder() for role in ROLES}
    control = {role: next(k for k, readers in RECEIVE.items() if role in readers) for role in ROLES}
    every_form = sorted({f for key in RECEIVE for f in forms(key)})
    for role in ROLES:
        bus = fleet.buses[role]
        for f in every_form:
            fleet.subscribe(bus, f, recorders[role].sample(f))
        fleet.subscribe(bus, control[role], recorders[role].sample("ctl"))

    def all_controls_arrived() -> bool:
        for key in RECEIVE:
            fleet.router.session.put(key, b"secret")
        for role in ROLES:
            fleet.router.session.put(control[role], f"ctl|{role}".encode())
        return all(
            recorders[r].has(lambda x, r=r: x[0] == "ctl") and entitled(r) <= handed(r)
            for r in ROLES
        )

    def entitled(role: str) -> set[str]:
        return {k for k, readers in RECEIVE.items() if role in readers}

    def handed(role: str) -> set[str]:
        return {k for _, k, p in recorders[role].snapshot() if p == b"secret"}

    wait_for(
        all_controls_arrived, TIMEOUT_S, "every role's readable keys and control sample", poll_s=0.1
    )
    for role in ROLES:  # what came before the control of the last round
        assert handed(role) - entitled(role) == set(), role
    TALLY["subscriptions"] = len(every_form) * len(ROLES)


# --- the legitimate traffic of every role -----------------------------------------------------


def test_every_role_still_does_its_job(fleet: SecureFleet) -> None:
    b = fleet.buses
    got = Recorder()
    subs = {  # role -> keys it listens to in the fleet
        "actor": [K.checkpoint("dp")],
        "store": [K.tag("ep-2")],
        "success": [K.committed("ep-2")],
        "reset": [K.reset_result(ATTACKER_CELL), K.operator_resolution("req-2")],
        "operator": [K.operator_request("req-2"), K.train_result("r-2")],
    }
    for role, keys in subs.items():
        for key in keys:
            fleet.subscribe(b[role], key, got.sample(role))
    fleet.subscribe(fleet.victim, K.reset_plan(VICTIM_CELL), got.sample("victim"))
    fleet.subscribe(fleet.victim, K.robot_estop(VICTIM_CELL), got.sample("victim"))
    fleet.serve(b["store"], K.store_episodes("list"), got.query("q", b"episodes"))
    fleet.serve(b["learner"], K.train_request(), got.query("q", b"trained"))
    fleet.serve(b["reset"], K.operator_queue(), got.query("q", b"queue"))
    puts = [
        ("learner", K.checkpoint("dp"), "actor"),
        ("success", K.tag("ep-2"), "store"),
        ("operator", K.tag("ep-2"), "store"),
        ("store", K.committed("ep-2"), "success"),
        ("actor", K.reset_result(ATTACKER_CELL), "reset"),
        ("operator", K.operator_resolution("req-2"), "reset"),
        ("reset", K.operator_request("req-2"), "operator"),
        ("learner", K.train_result("r-2"), "operator"),
        ("reset", K.reset_plan(VICTIM_CELL), "victim"),
        ("operator", K.robot_estop(VICTIM_CELL), "victim"),
    ]

    def delivered() -> bool:
        for sender, key, _ in puts:
            b[sender].session.put(key, f"legit|{sender}|{key}".encode())
        seen = {(t, p) for t, _, p in got.snapshot()}
        return all((to, f"legit|{s}|{k}".encode()) in seen for s, k, to in puts)

    wait_for(delivered, TIMEOUT_S, "every role's legitimate puts", poll_s=0.1)
    for role, key, answer in [
        ("success", K.store_episodes("list"), b"episodes"),
        ("learner", K.store_episodes("list"), b"episodes"),
        ("operator", K.train_request(), b"trained"),
        ("operator", K.operator_queue(), b"queue"),
    ]:
        assert drain(b[role].session.get(key, payload=b"q", timeout=5)) == [answer], (role, key)
    nodes = {(r, ATTACKER_CELL if r == "actor" else r) for r in ROLES}
    wait_for(
        lambda: nodes <= set(b["operator"].alive()),
        TIMEOUT_S,
        "every role's liveliness token",
    )


def test_a_publisher_declared_first_reaches_a_later_subscriber(fleet: SecureFleet) -> None:
    """Declared publishers (cell status, heartbeats, telemetry) send only to subscribers the
    router told them of: a subscriber that comes later must still be told (egress
    declarations), or a cell's status never reaches a reset service started after it."""
    actor, reset = fleet.buses["actor"], fleet.buses["reset"]
    pub = actor.session.declare_publisher(K.cell_status("cell-0"))
    try:
        got = Recorder()
        fleet.subscribe(reset, K.cell_status_all(), got.sample("status"))

        def arrived() -> bool:
            pub.put(b"ready")
            return got.has(lambda x: x[2] == b"ready")

        wait_for(arrived, TIMEOUT_S, "the status at the later subscriber", poll_s=0.1)
    finally:
        pub.undeclare()


def test_config_under_test_is_the_shipped_one(fleet: SecureFleet) -> None:
    """The router runs broker_cfg/lan-secure-router.json5 as generated: deny by default, and no
    rule on a whole fleet but the operator's subscriber declaration and everyone's view of
    declarations (tests above show neither lets data through)."""
    text = (Path(fleet.out) / "router-loopback.json5").read_text()
    assert 'default_permission: "deny"' in text
    assert '"autoil/**"' not in text
    assert text.count('"autoil/*/**"') == 2


def test_fleet_binding(tmp_path: Path) -> None:
    """``make_fleet_secrets.py --fleet NAME`` narrows every rule to that fleet; a name that
    could widen a key is refused."""
    base = [
        sys.executable,
        str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
        "--out",
        str(tmp_path),
        "--host",
        "127.0.0.1",
    ]
    bad = subprocess.run([*base, "--fleet", "*"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--fleet" in bad.stderr
    assert not (tmp_path / "router.json5").exists()
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make certificates")
    subprocess.run([*base, "--fleet", "prod-1", "--cells", "1"], check=True, capture_output=True)
    text = (tmp_path / "router.json5").read_text()
    assert '"autoil/*/' not in text and '"autoil/prod-1/store/ingest/cell-0/*/*"' in text
    zenoh.Config.from_file(str(tmp_path / "router.json5"))


def test_zz_record_wildcard_attacks(record) -> None:
    """Runs last in this module (file order): one RELIABILITY.md row for the attacks above."""
    if not TALLY:
        pytest.skip("the attack tests did not run in this session")
    kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(TALLY.items()))
    record(
        "security",
        "wildcard keys under each role's credentials (ACL)",
        f"router on the shipped broker_cfg/lan-secure-router.json5 (TLS, usrpwd, access "
        f"control) with one session per role ({', '.join(ROLES)}); every privileged key in "
        f"its exact, *, ** and prefix-wildcard forms, per role: {kinds}",
        "every attack refused: no attacker's put or query reached the router's witness, no "
        "rogue queryable (autoil/** included) got another's query, subscriptions were handed "
        "only what the role may read; the store alone answered the victim's ingest query and "
        "the legitimate plan, announcement and upload went through",
        inputs=sum(TALLY.values()),
    )
