"""The secure LAN configs of broker_cfg/ enforced on a running fleet: TLS on loopback with
certificates the test makes (broker_cfg/make_fleet_secrets.py), a password per role, the ACL.

Real processes: ``autoil router`` (lan-secure-router.json5 as generated) and ``autoil store``
(client-store.json5); in-process clients with the generated client configs act as the actor,
the learner and outsiders.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from actors.checkpoints import CheckpointFollower
from bus import codec
from bus.blobs import put_blob
from bus.config import BusConfig
from bus.errors import BusError
from bus.messages import EpisodeQuery
from bus.session import Bus, RemoteError
from bus.signing import Signer, Verifier, generate_keypair
from episodes import store_client as sc
from episodes.synthetic import synthetic_episode
from tests.actors.test_checkpoint_follower import OBS_SPEC, FakePolicy, blob, wait
from tests.conftest import Procs
from tests.faults.fleet import secure_router
from tests.faults.test_signing import ann_of

FLEET = "secure"


@pytest.fixture
def secure(tmp_path: Path, procs: Procs) -> Path:
    out = secure_router(tmp_path, procs, FLEET, "--cell", "cell-0", "--cell", "cell-2")
    procs.start(
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(tmp_path / "store"),
        "--mode",
        "client",
        "--config",
        str(out / "client-store.json5"),
        "--fleet",
        FLEET,
        "--set",
        f'store.checkpoint_public_key="{out / "checkpoint-signing.pub"}"',
        wait_for="serving",
        timeout_s=30,
    )
    return out


def client(out: Path, role: str, edit=None, node: str = "t", cell: str = "cell-0") -> Bus:
    """A session with the generated credentials of ``role``; an actor is ``cell``'s own identity
    (there is no shared actor credential), node id the cell."""
    user = f"actor-{cell}" if role == "actor" else role
    path = out / f"client-{user}.json5"
    if edit is not None:
        path.with_name(f"edited-{user}.json5").write_text(edit(path.read_text()))
        path = path.with_name(f"edited-{user}.json5")
    return Bus(
        BusConfig(mode="client", zenoh_config=str(path), fleet=FLEET, query_timeout_s=3.0),
        role,
        cell if role == "actor" else f"{role}-{node}",
    )


def test_acl_tls_and_signatures_on_a_running_fleet(secure: Path, tmp_path: Path, record) -> None:
    out = secure
    signer = Signer.from_file(out / "checkpoint-signing.key")  # the fleet's learner key
    verifier = Verifier.from_file(out / "checkpoint-signing.pub")
    stranger = Signer.from_file(generate_keypair(tmp_path / "k")[0])  # any other key
    refused = {
        "no credentials": lambda t: "\n".join(x for x in t.splitlines() if "usrpwd" not in x),
        "a wrong password": lambda t: t.replace('password: "', 'password: "x'),
        "plain tcp": lambda t: t.replace('"tls/', '"tcp/'),
    }
    # a store on the secure fleet without the learner's public key does not start
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "store",
            "--root",
            str(tmp_path / "store-2"),
            "--mode",
            "client",
            "--config",
            str(out / "client-store.json5"),
            "--fleet",
            FLEET,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    said = res.stdout + res.stderr
    assert res.returncode == 2 and "store.checkpoint_public_key" in said, said[-2000:]
    for why, edit in refused.items():  # outsiders cannot even open a session, so cannot publish
        with pytest.raises(BusError):
            client(out, "actor", edit).close()
            pytest.fail(f"a session with {why} joined the fleet")
    with (
        client(out, "actor") as actor,
        client(out, "learner") as learner,
        client(out, "actor", cell="cell-2") as other_actor,
    ):
        deadline = time.monotonic() + 20
        while ("store", "store-0") not in actor.alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        ack = sc.send_episode(actor, synthetic_episode("cell-0-sec-1", 10), timeout_s=5)
        assert ack.status == "committed", ack  # the actor's own job works over TLS + ACL
        # an authenticated store commits an episode only under an id that begins with its cell
        ack = sc.send_episode(actor, synthetic_episode("sec-ep-2", 10), timeout_s=5)  # cell-0's
        assert ack.status == "rejected" and "does not begin with 'cell-0-'" in ack.reason, ack
        # the follower runs on another actor's session: what the router forwards is what counts
        follower = CheckpointFollower(
            other_actor, "dp", OBS_SPEC, 7, loader=FakePolicy, verifier=verifier
        )
        follower.start()
        # an actor's credentials cannot upload checkpoint blobs nor announce checkpoints
        evil = blob(66)
        with pytest.raises(BusError):
            put_blob(actor, actor.keys.store_checkpoints("put"), "dp.evil", evil, "{}", timeout_s=2)
        actor.put(
            actor.keys.checkpoint("dp"), signer.sign(ann_of("evil", evil), learner.cfg.fleet)
        )  # even signed
        time.sleep(1.5)
        assert follower.stats["announcements"] == 0 and follower.latest() is None, follower.stats
        assert not sc.list_checkpoints(learner), "an actor stored a checkpoint"
        # the learner's credentials alone do not store a checkpoint: the learner's key signs it
        good = blob(1)
        forged = {  # sidecar -> what the store must refuse
            "unsigned": "{}",
            "signed by another key": json.dumps(
                {
                    "announcement": codec.encode(
                        stranger.sign(ann_of("v1", good), learner.cfg.fleet)
                    ).hex()
                }
            ),
            "signed for another blob": json.dumps(
                {
                    "announcement": codec.encode(
                        signer.sign(ann_of("v1", blob(2)), learner.cfg.fleet)
                    ).hex()
                }
            ),
            "signed for another fleet": json.dumps(
                {"announcement": codec.encode(signer.sign(ann_of("v1", good), "other-fleet")).hex()}
            ),
        }
        for why, sidecar in forged.items():
            with pytest.raises(RemoteError, match="unauthorized"):
                put_blob(learner, learner.keys.store_checkpoints("put"), "dp.v1", good, sidecar)
                pytest.fail(f"the store kept a checkpoint {why}")
        assert not sc.list_checkpoints(learner), "the store kept an unsigned checkpoint"
        # the learner's credentials and key can; its signed announcement reaches the actor, loads
        put_blob(
            learner,
            learner.keys.store_checkpoints("put"),
            "dp.v1",
            good,
            json.dumps(
                {
                    "announcement": codec.encode(
                        signer.sign(ann_of("v1", good), learner.cfg.fleet)
                    ).hex()
                }
            ),
        )
        learner.put(
            learner.keys.checkpoint("dp"), signer.sign(ann_of("v1", good), learner.cfg.fleet)
        )
        assert wait(lambda: follower.latest() is not None), follower.stats
        assert follower.latest()[0] == "v1"
        rows = sc.list_episodes(learner, EpisodeQuery())
        assert [r.episode_id for r in rows] == ["cell-0-sec-1"]
        follower.stop()
    record(
        "security",
        "outsiders and an actor's credentials on the secure LAN fleet",
        "router + store processes on broker_cfg/lan-secure-*.json5 as generated (TLS on loopback, "
        "test-made CA, usrpwd, ACL); clients with no credentials, a wrong password, plain tcp; "
        "actor credentials uploading a checkpoint blob and announcing a (validly signed) "
        "checkpoint; learner credentials uploading a checkpoint unsigned, signed by another key, "
        "for another blob, for another fleet; actor credentials sending an episode whose id does "
        "not begin with its cell id",
        "the 3 outsiders cannot open a session (so cannot publish episodes); the actor's upload "
        "got no reply and stored nothing, its announcement never reached any follower; the "
        "store refused the learner's 4 forged uploads (unauthorized) and the misnamed episode "
        "(rejected: cell id); the actor's episode and the learner's signed checkpoint went "
        "through",
        acked=1,
        present=sum(r.episode_id == "cell-0-sec-1" for r in rows),
        inputs=len(refused) + 3 + len(forged),
    )
