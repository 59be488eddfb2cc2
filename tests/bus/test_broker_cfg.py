"""Every JSON5 file in broker_cfg/ loads as a Zenoh config; the loopback one runs a router; the
secure LAN configs (TLS, user/password, access control) refuse and filter what they should."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from broker_cfg.make_fleet_secrets import bundle_files
from bus.config import BusConfig
from bus.session import Bus, zenoh_config
from tests.conftest import REPO, free_port

FILES = sorted((REPO / "broker_cfg").glob("*.json5"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_broker_configs_parse(path: Path) -> None:
    zenoh_config(BusConfig(zenoh_config=str(path)))


def test_router_from_file_and_client(tmp_path: Path) -> None:
    port = free_port()
    text = (REPO / "broker_cfg" / "loopback-router.json5").read_text().replace("7447", str(port))
    f = tmp_path / "r.json5"
    f.write_text(text)
    with (
        Bus(BusConfig(mode="router", zenoh_config=str(f)), "router", "r"),
        Bus(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)), "c", "c1") as client,
    ):
        assert ("router", "r") in client.alive()


def test_bad_zenoh_file_is_a_config_error(tmp_path: Path) -> None:
    from bus.errors import ConfigError

    f = tmp_path / "bad.json5"
    f.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        zenoh_config(BusConfig(zenoh_config=str(f)))
    assert zenoh  # imported for the real library


# --- the secure LAN fleet: TLS, user/password authentication, access control ------------------

SECRETS = REPO / "broker_cfg" / "make_fleet_secrets.py"


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """Secrets made by broker_cfg/make_fleet_secrets.py for a router on a free loopback port."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make certificates")
    out, port = tmp_path_factory.mktemp("fleet-secrets"), free_port()
    res = subprocess.run(
        [
            sys.executable,
            str(SECRETS),
            "--out",
            str(out),
            "--host",
            "127.0.0.1",
            "--host",
            "localhost",
            "--port",
            str(port),
            "--cells",
            "2",
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    return out, port


def _client(secure: tuple[Path, int], role: str, edit: Callable[[str], str] | None = None) -> Bus:
    """A client session from the generated ``client-ROLE.json5``, optionally edited first; the
    actor is cell-0's own identity (``client-actor-cell-0.json5``, node id cell-0)."""
    out, _ = secure
    user, node = ("actor-cell-0", "cell-0") if role == "actor" else (role, f"{role}-test")
    path = out / f"client-{user}.json5"
    if edit is not None:
        edited = out / f"client-{user}-edited.json5"
        edited.write_text(edit(path.read_text()))
        path = edited
    return Bus(BusConfig(mode="client", zenoh_config=str(path)), role, node)


def test_secrets_and_secure_templates(secure: tuple[Path, int]) -> None:
    out, port = secure
    users = dict(line.split(":", 1) for line in (out / "users.txt").read_text().splitlines())
    assert set(users) == {
        *("store", "success", "reset", "learner", "operator", "viewer"),
        *("actor-cell-0", "actor-cell-1"),
    }  # no shared actor user: one identity per cell
    assert len(set(users.values())) == len(users)
    for name in ("router.key", "ca.key", "users.txt", "client-actor-cell-0.json5"):
        assert (out / name).stat().st_mode & 0o077 == 0, name
    assert out.stat().st_mode & 0o077 == 0
    # one bundle per role: its own files only, no other role's password, never the CA key
    bundles = {d.name: d for d in (out / "roles").iterdir()}
    assert set(bundles) == {"router", *users}
    for role, folder in bundles.items():
        names = {f.name for f in folder.iterdir()}
        assert names == set(bundle_files(role)) and "ca.key" not in names, (role, names)
        assert folder.stat().st_mode & 0o077 == 0, role
        for f in folder.iterdir():
            assert f.read_bytes() == (out / f.name).read_bytes(), f
            if not f.name.endswith((".pem", ".pub")):
                assert f.stat().st_mode & 0o077 == 0, f
        if role != "router":
            text = "".join(f.read_text() for f in folder.iterdir())
            assert [r for r, pw in users.items() if pw in text] == [role], role
    # the checkpoint signing pair: the learner signs; actors, operators and the store verify
    assert "checkpoint-signing.key" in bundle_files("learner")
    assert {"actor-cell-0", "actor-cell-1", "operator", "store"} == {
        r for r in bundles if "checkpoint-signing.pub" in bundle_files(r)
    }
    from bus.signing import Signer, Verifier
    from tests.faults.test_signing import ann_of

    ann = Signer.from_file(bundles["learner"] / "checkpoint-signing.key").sign(
        ann_of("v1", b"x"), "f"
    )
    Verifier.from_file(bundles["actor-cell-0"] / "checkpoint-signing.pub").verify(ann, "f")
    router = zenoh.Config.from_file(str(out / "router.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == [f"tls/0.0.0.0:{port}"]
    assert json.loads(router.get_json("access_control/enabled")) is True
    client = zenoh.Config.from_file(str(out / "client-learner.json5"))
    assert json.loads(client.get_json("transport/auth/usrpwd/password")) == users["learner"]
    assert json.loads(client.get_json("mode")) == "client"


@pytest.fixture
def secure_router(secure: tuple[Path, int]) -> Iterator[None]:
    out, port = secure
    text = (out / "router.json5").read_text().replace("tls/0.0.0.0:", "tls/127.0.0.1:")
    (out / "router-loopback.json5").write_text(text)
    with Bus(
        BusConfig(mode="router", zenoh_config=str(out / "router-loopback.json5")),
        "router",
        "secure-r",
    ):
        yield


def test_tls_and_passwords(secure: tuple[Path, int], secure_router: None) -> None:
    from bus.errors import BusError

    out, port = secure
    with _client(secure, "actor") as actor:
        assert ("router", "secure-r") in actor.alive()
    refused: dict[str, Callable[[str], str]] = {
        "a wrong password": lambda t: t.replace('password: "', 'password: "x'),
        "an unknown user": lambda t: t.replace('user: "actor-cell-0"', 'user: "intruder"'),
        "no credentials": lambda t: "\n".join(x for x in t.splitlines() if "usrpwd" not in x),
        "plain tcp": lambda t: t.replace('"tls/127.0.0.1', '"tcp/127.0.0.1'),
        "another CA": lambda t: t.replace(f"{out}/ca.pem", str(out / "other-ca.pem")),
    }
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            str(out / "other-ca.key"),
            "-out",
            str(out / "other-ca.pem"),
            "-days",
            "2",
            "-subj",
            "/CN=other",
        ],
        check=True,
        capture_output=True,
    )
    for why, edit in refused.items():
        with pytest.raises(BusError):
            _client(secure, "actor", edit).close()
            pytest.fail(f"a client with {why} connected")


def test_access_control(secure: tuple[Path, int], secure_router: None) -> None:
    """Actors publish telemetry and reset results but cannot announce checkpoints or commits,
    resolve or raise operator requests, publish tags, plans or training results; learners
    announce, operators resolve."""
    got: list[tuple[str, bytes]] = []
    with (
        _client(secure, "operator") as watcher,
        _client(secure, "actor") as actor,
        _client(secure, "learner") as learner,
    ):
        k = watcher.keys
        watcher.session.declare_subscriber(
            f"{k.root}/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
        )
        time.sleep(0.5)
        actor.session.put(k.checkpoint("dp"), b"actor-announce")
        actor.session.put(k.operator_resolution("req-1"), b"actor-resolve")
        actor.session.put(k.tag("ep-1"), b"actor-tag")
        actor.session.put(k.telemetry("cell-0", "steps"), b"actor-telemetry")
        actor.session.put(k.committed("ep-1"), b"actor-commit")
        actor.session.put(k.reset_plan("cell-1"), b"actor-plan")
        actor.session.put(k.operator_request("req-3"), b"actor-request")
        actor.session.put(k.train_result("r-1"), b"actor-train-result")
        actor.session.put(k.reset_result("cell-0"), b"actor-reset-result")
        learner.session.put(k.checkpoint("dp"), b"learner-announce")
        learner.session.put(k.operator_resolution("req-1"), b"learner-resolve")
        watcher.session.put(k.operator_resolution("req-2"), b"operator-resolve")
        deadline = time.monotonic() + 5
        while len(got) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        learner.session.declare_queryable(
            k.checkpoint("dp"), lambda q: q.reply(k.checkpoint("dp"), b"learner-latest")
        )
        actor.session.declare_queryable(
            k.checkpoint("dp"), lambda q: q.reply(k.checkpoint("dp"), b"actor-latest")
        )
        time.sleep(0.5)
        replies = {
            r.ok.payload.to_bytes()
            for r in watcher.session.get(k.checkpoint("dp"), timeout=2)
            if r.ok
        }
    payloads = {p for _, p in got}
    assert payloads == {
        b"actor-telemetry",
        b"actor-reset-result",
        b"learner-announce",
        b"operator-resolve",
    }, got
    assert replies == {b"learner-latest"}


def test_roles_cannot_pose_as_services(secure: tuple[Path, int], secure_router: None) -> None:
    """An actor's credentials cannot hold a store's (or learner's) liveliness token; the store's
    own token is seen."""
    with (
        _client(secure, "operator") as watcher,
        _client(secure, "actor") as actor,
        _client(secure, "store") as store,
    ):
        k = watcher.keys
        fake = actor.session.liveliness().declare_token(k.alive("store", "fake-store"))
        fake_learner = actor.session.liveliness().declare_token(k.alive("learner", "fake"))
        real = store.session.liveliness().declare_token(k.alive("store", "store-1"))
        own = actor.session.liveliness().declare_token(k.alive("actor", "cell-0"))
        deadline = time.monotonic() + 5
        while ("store", "store-1") not in (seen := set(watcher.alive())):
            assert time.monotonic() < deadline, seen
            time.sleep(0.1)
        time.sleep(0.5)
        seen = set(watcher.alive())
        for token in (fake, fake_learner, real, own):
            token.undeclare()
    assert ("store", "store-1") in seen and ("actor", "cell-0") in seen
    assert ("store", "fake-store") not in seen and ("learner", "fake") not in seen
