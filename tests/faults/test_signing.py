"""Signed checkpoint announcements against a real store: the learner signs, actors verify.

Unsigned, tampered (version, sha256, step, signature bytes) and foreign-key announcements are
refused and counted before their version is marked seen, so a forgery sent first cannot shadow
the real announcement; the last good policy stays in use. Pinned versions are verified through
the signed announcement stored in the checkpoint's sidecar.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path

import pytest

from actors.announcements import LEDGER_NAME, AnnouncementLedger
from actors.checkpoints import CheckpointFollower
from bus import codec
from bus.blobs import put_blob
from bus.config import BusConfig
from bus.errors import ConfigError
from bus.messages import CheckpointAnnouncement, Ok, PolicySpec, TensorSpec
from bus.session import Bus
from bus.signing import Signer, Verifier, generate_keypair
from tests.actors.test_checkpoint_follower import OBS_SPEC, FakePolicy, blob, wait

SPEC = PolicySpec(obs={"robot0_eef_pos": TensorSpec((3,), "float32")}, action_dim=7)


def ann_of(version: str, data: bytes) -> CheckpointAnnouncement:
    return CheckpointAnnouncement(
        policy="dp",
        version=version,
        sha256=hashlib.sha256(data).hexdigest(),
        size_bytes=len(data),
        spec=SPEC,
        t_unix_ns=time.time_ns(),
    )


def test_tampered_or_unsigned_announcements_are_refused(
    store_factory, tmp_path: Path, record
) -> None:
    s = store_factory()
    signer = Signer.from_file(generate_keypair(tmp_path / "k")[0])
    other = Signer.from_file(generate_keypair(tmp_path / "other")[0])
    verifier = Verifier.from_file(tmp_path / "k" / "checkpoint-signing.pub")
    learner = s.client
    FLEET = learner.cfg.fleet
    with Bus(
        BusConfig(connect=(f"tcp/127.0.0.1:{s.port}",), fleet=learner.cfg.fleet), "actor", "a0"
    ) as actor:
        follower = CheckpointFollower(
            actor, "dp", OBS_SPEC, 7, loader=FakePolicy, verifier=verifier
        )
        follower.start()
        key = learner.keys.checkpoint("dp")
        b1, b2 = blob(1), blob(2)
        for name, data in (("dp.v1", b1), ("dp.v2", b2)):
            put_blob(learner, learner.keys.store_checkpoints("put"), name, data, "{}")
        good1 = signer.sign(ann_of("v1", b1), FLEET)
        learner.put(key, good1)
        assert wait(lambda: follower.latest() is not None) and follower.latest()[0] == "v1"
        good2 = signer.sign(ann_of("v2", b2), FLEET)
        flipped = bytearray(good2.signature)
        flipped[5] ^= 1
        attacks = {
            "unsigned": ann_of("v2", b2),
            "signed by another key": other.sign(ann_of("v2", b2), FLEET),
            "version changed after signing": replace(good1, version="v2"),
            "sha256 changed after signing": replace(good2, sha256=hashlib.sha256(b1).hexdigest()),
            "step changed after signing": replace(good2, step=999),
            "one signature bit flipped": replace(good2, signature=bytes(flipped)),
            "truncated signature": replace(good2, signature=good2.signature[:10]),
            "signed for another fleet": signer.sign(ann_of("v2", b2), "another-fleet"),
        }
        for forged in attacks.values():  # all name v2 before the real v2 arrives
            learner.put(key, forged)
        assert wait(lambda: follower.stats["bad_signature"] >= len(attacks)), follower.stats
        assert follower.latest()[0] == "v1", "a forged announcement was swapped in"
        assert "signature" in follower.last_error or "signed" in follower.last_error
        learner.put(key, good2)  # the real v2 is not shadowed by the forgeries
        assert wait(lambda: follower.latest()[0] == "v2"), follower.stats
        assert follower.stats["loaded"] == 2 and follower.stats["bad_signature"] == len(attacks)
        follower.stop()
        # a replay: a fresh actor that has seen v2 is offered the older, validly signed v1
        fresh = CheckpointFollower(actor, "dp", OBS_SPEC, 7, loader=FakePolicy, verifier=verifier)
        fresh.start()
        learner.put(key, good2)
        assert wait(lambda: fresh.latest() is not None) and fresh.latest()[0] == "v2"
        learner.put(key, good1)
        assert wait(lambda: fresh.stats["replayed"] == 1), fresh.stats
        assert fresh.latest()[0] == "v2" and "replay" in fresh.last_error
        fresh.stop()
    record(
        "security",
        "tampered, forged or unsigned checkpoint announcement",
        f"{len(attacks)} forgeries of v2 ({', '.join(attacks)}) put on checkpoints/dp before the "
        "real signed v2, to an actor's follower holding the learner's Ed25519 public key",
        f"all {len(attacks)} refused and counted (bad_signature), v1 kept in use, then the real "
        "v2 loaded (forgeries cannot shadow it); a fresh actor that had v2 refused the replayed "
        "older signed v1",
        inputs=len(attacks) + 1,
    )


def test_pinned_versions_are_verified_from_the_store(store_factory, tmp_path: Path, record) -> None:
    s = store_factory()
    signer = Signer.from_file(generate_keypair(tmp_path / "k")[0])
    other = Signer.from_file(generate_keypair(tmp_path / "o")[0])
    verifier = Verifier.from_file(tmp_path / "k" / "checkpoint-signing.pub")
    c = s.client
    cases = {"v1": ("signed", signer), "v2": ("unsigned", None), "v3": ("foreign key", other)}
    for i, (version, (_, who)) in enumerate(cases.items()):
        data = blob(10 + i)
        ann = ann_of(version, data)
        sidecar = {"announcement": codec.encode(who.sign(ann, c.cfg.fleet)).hex()} if who else {}
        put_blob(c, c.keys.store_checkpoints("put"), f"dp.{version}", data, json.dumps(sidecar))
    outcome = {}
    for version in cases:
        f = CheckpointFollower(
            c,
            "dp",
            OBS_SPEC,
            7,
            loader=FakePolicy,
            pinned=version,
            verifier=verifier,
            fetch_timeout_s=3,
        )
        f.start()
        assert wait(lambda: f.latest() is not None or f.stats["bad_signature"] > 0)  # noqa: B023
        outcome[version] = "loaded" if f.latest() else "refused"
        assert bool(f.refused) == (outcome[version] == "refused")  # the actor stops on it
        f.stop()
    assert outcome == {"v1": "loaded", "v2": "refused", "v3": "refused"}, outcome
    record(
        "security",
        "pinned checkpoint without a valid signature",
        "actors pinned to v1 (signed sidecar announcement), v2 (none), v3 (another key)",
        "v1 loaded; v2 and v3 refused and counted",
        inputs=3,
    )


def test_an_authenticated_fleet_requires_signing(tmp_path: Path, caplog) -> None:
    """On a fleet whose Zenoh config authenticates, a learned actor without the learner's public
    key and a learner without a signing key refuse to start, naming the key and the way out;
    ``allow_unsigned...`` lets them, loudly."""
    import logging
    import threading
    from types import SimpleNamespace

    import pytest

    from actors.actor import ActorConfig, run
    from bus.errors import ConfigError
    from bus.signing import require_signing
    from learner.service import Learner, LearnerConfig
    from learner.train import ExperimentConfig

    secure = SimpleNamespace(bus=SimpleNamespace(authenticated=True))  # the actor reads store.bus
    with pytest.raises(
        ConfigError, match=r"actor\.checkpoint_public_key.*allow_unsigned_checkpoints"
    ):
        run(ActorConfig(policy="learned"), secure, threading.Event(), "h")  # type: ignore[arg-type]
    with Bus(BusConfig(listen=("tcp/127.0.0.1:0",)), "learner", "l0") as bus:
        bus.authenticated = True
        with pytest.raises(ConfigError, match=r"learner\.signing_key.*learner\.allow_unsigned"):
            Learner(bus, LearnerConfig(work_dir=str(tmp_path / "w")), ExperimentConfig())
        key = generate_keypair(tmp_path / "k")[0]
        with caplog.at_level(logging.WARNING):
            for cfg in (
                LearnerConfig(work_dir=str(tmp_path / "w"), signing_key=str(key)),
                LearnerConfig(work_dir=str(tmp_path / "w"), allow_unsigned=True),
            ):
                started = Learner(bus, cfg, ExperimentConfig())
                started.hb.stop()
                started.telemetry.close()
        assert caplog.text.count("UNSIGNED CHECKPOINTS") == 1  # the allowed one only
    log = logging.getLogger("t")
    require_signing(False, False, False, "x", "a.b", log)  # an open fleet: nothing required


def _signed_store(store_factory, tmp_path: Path, versions: tuple[str, ...]):
    """A store holding ``dp.<v>`` for each version, each sidecar with its signed announcement
    (as the learner stores them, readable by anyone in the checkpoint listing); and the keys."""
    s = store_factory()
    signer = Signer.from_file(generate_keypair(tmp_path / "k")[0])
    verifier = Verifier.from_file(tmp_path / "k" / "checkpoint-signing.pub")
    anns = {}
    t0 = time.time_ns()
    for i, version in enumerate(versions):
        data = blob(20 + i)
        # distinct, increasing announcement times (1 ms apart), set rather than slept for
        unsigned = dataclasses.replace(ann_of(version, data), t_unix_ns=t0 + i * 1_000_000)
        ann = signer.sign(unsigned, s.client.cfg.fleet)
        sidecar = json.dumps({"announcement": codec.encode(ann).hex()})
        put_blob(s.client, s.client.keys.store_checkpoints("put"), f"dp.{version}", data, sidecar)
        anns[version] = ann
    return s, signer, verifier, anns


def _listed_announcement(bus: Bus, version: str) -> CheckpointAnnouncement:
    """What any session can read back from the store: the stored signed announcement."""
    reply = bus.query(bus.keys.store_checkpoints("list"), None, Ok, timeout_s=5.0)
    (row,) = [r for r in json.loads(reply.detail) if r.get("version") == version]
    return codec.decode(bytes.fromhex(row["announcement"]), CheckpointAnnouncement)


def test_a_far_future_announcement_cannot_block_later_ones(
    store_factory, tmp_path: Path, record
) -> None:
    s, signer, verifier, anns = _signed_store(store_factory, tmp_path, ("v1", "v2"))
    c = s.client
    key = c.keys.checkpoint("dp")
    follower = CheckpointFollower(c, "dp", OBS_SPEC, 7, loader=FakePolicy, verifier=verifier)
    follower.start()
    try:
        c.put(key, anns["v1"])
        assert wait(lambda: follower.latest() is not None) and follower.latest()[0] == "v1"
        data = blob(99)
        put_blob(c, c.keys.store_checkpoints("put"), "dp.vfuture", data, "{}")
        year_ns = 365 * 24 * 3600 * 10**9
        future = signer.sign(
            replace(ann_of("vfuture", data), t_unix_ns=time.time_ns() + year_ns), c.cfg.fleet
        )
        c.put(key, future)  # validly signed (a learner with a wrong clock, or a stolen key)
        assert wait(lambda: follower.stats["refused"] >= 1), follower.stats
        assert "ahead" in follower.last_error and "skew" in follower.last_error
        c.put(key, anns["v2"])  # the real next one, dated now
        assert wait(lambda: follower.latest()[0] == "v2"), (follower.stats, follower.last_error)
        assert follower.stats["replayed"] == 0 and follower.stats["loaded"] == 2
    finally:
        follower.stop()
    record(
        "security",
        "checkpoint announcement signed with a far-future time",
        "a validly signed announcement dated one year ahead put on checkpoints/dp between v1 "
        "and v2, to an actor's follower (default skew 300 s)",
        "refused as beyond the allowed clock skew (never the newest), v2 dated now loaded after "
        "it (not taken for a replay)",
        inputs=3,
    )


def test_replays_are_refused_after_an_actor_restart(store_factory, tmp_path: Path, record) -> None:
    s, _, verifier, anns = _signed_store(store_factory, tmp_path, ("v1", "v2", "v3"))
    c = s.client
    key = c.keys.checkpoint("dp")
    spool = tmp_path / "spool-cell-0"  # the actor's state directory

    def follower(**kw) -> CheckpointFollower:
        f = CheckpointFollower(
            c,
            "dp",
            OBS_SPEC,
            7,
            loader=FakePolicy,
            verifier=verifier,
            ledger=AnnouncementLedger(spool / LEDGER_NAME),  # read afresh: a new process
            fetch_timeout_s=3,
            **kw,
        )
        f.start()
        return f

    first = follower()
    try:
        c.put(key, anns["v2"])
        assert wait(lambda: first.latest() is not None) and first.latest()[0] == "v2"
    finally:
        first.stop()
    old = _listed_announcement(c, "v1")  # any session can read every old signed one
    restarted = follower()
    try:
        c.put(key, old)
        assert wait(lambda: restarted.stats["replayed"] == 1), restarted.stats
        assert restarted.latest() is None and "replay" in restarted.last_error
        c.put(key, anns["v2"])  # the newest one itself is no replay after a restart
        assert wait(lambda: restarted.latest() is not None) and restarted.latest()[0] == "v2"
        c.put(key, anns["v3"])
        assert wait(lambda: restarted.latest()[0] == "v3"), restarted.stats
    finally:
        restarted.stop()
    persisted = json.loads((spool / LEDGER_NAME).read_text())["policies"]["dp"]
    assert persisted["version"] == "v3" and persisted["t_unix_ns"] == anns["v3"].t_unix_ns
    pinned = follower(pinned="v1")  # the conductor asks for an older version explicitly
    try:
        assert wait(lambda: pinned.latest() is not None or bool(pinned.refused))
        assert pinned.latest()[0] == "v1" and not pinned.refused, pinned.last_error
    finally:
        pinned.stop()
    assert json.loads((spool / LEDGER_NAME).read_text())["policies"]["dp"]["version"] == "v3"
    (spool / LEDGER_NAME).write_text("{not json")
    with pytest.raises(ConfigError, match="replay protection"):
        AnnouncementLedger(spool / LEDGER_NAME)
    record(
        "security",
        "replay of an old signed checkpoint announcement after an actor restart",
        "an actor's follower accepts v2, stops; a new follower on the same spool directory is "
        "offered v1's signed announcement read back from the store's checkpoint listing",
        "refused as a replay (the newest accepted announcement persisted in the spool), v2 "
        "and then v3 accepted; a pinned v1 (the conductor's explicit request) still loads and "
        "leaves the record at v3; a corrupt record file is an error naming it",
        inputs=3,
    )
