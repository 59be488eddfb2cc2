"""CheckpointFollower against a real store: fetch, verify, refuse tampered or misfit checkpoints."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
from safetensors.numpy import save as st_save

from actors.checkpoints import CheckpointFollower
from bus.blobs import put_blob
from bus.config import BusConfig
from bus.messages import CheckpointAnnouncement, PolicySpec, TensorSpec
from bus.session import Bus
from tests.conftest import Procs, free_port

OBS_SPEC = {"robot0_eef_pos": ((3,), "float32"), "object": ((10,), "float32")}


class FakePolicy:
    def __init__(self, blob: bytes, sha256: str):
        self.version = hashlib.sha256(blob).hexdigest()[:8]
        self.blob = blob
        self.spec = PolicySpec(obs={}, action_dim=7)

    def check_cell(self, obs_spec, action_dim, action_space="delta") -> None:
        assert action_dim == 7


def blob(i: int) -> bytes:
    return st_save({"w": np.full(4, i, dtype=np.float32)}, metadata={"i": str(i)})


def announce(bus: Bus, version: str, data: bytes, *, sha: str | None = None, da: int = 7) -> None:
    spec = PolicySpec(obs={"robot0_eef_pos": TensorSpec((3,), "float32")}, action_dim=da)
    msg = CheckpointAnnouncement(
        policy="dp",
        version=version,
        sha256=sha or hashlib.sha256(data).hexdigest(),
        size_bytes=len(data),
        spec=spec,
        t_unix_ns=time.time_ns(),
    )
    bus.put(bus.keys.checkpoint("dp"), msg)
    return msg


def wait(pred, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred():
        time.sleep(0.05)
    return pred()


def test_follow_fetch_verify_and_refuse(procs: Procs, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs.store(str(tmp_path), ep)
    with (
        Bus(BusConfig(connect=(ep,)), "learner", "l0") as learner,
        Bus(BusConfig(connect=(ep,)), "actor", "a0") as actor,
    ):
        latest_ann: list = []
        learner.queryable(learner.keys.checkpoint("dp"), None, lambda _k, _r: latest_ann[-1])
        follower = CheckpointFollower(actor, "dp", OBS_SPEC, 7, loader=FakePolicy)
        follower.start()
        b1 = blob(1)
        put_blob(learner, learner.keys.store_checkpoints("put"), "dp.v1", b1, "{}")
        latest_ann.append(announce(learner, "v1", b1))
        assert wait(lambda: follower.latest() is not None)
        version, policy = follower.latest()
        assert version == "v1" and policy.blob == b1

        b2 = blob(2)  # announced with a sha256 that is not the blob's: refused, v1 stays
        put_blob(learner, learner.keys.store_checkpoints("put"), "dp.v2", b2, "{}")
        announce(learner, "v2", b2, sha="f" * 64)
        announce(learner, "v3", b2, da=9)  # does not fit the cell: refused before fetching
        assert wait(lambda: follower.stats["refused"] >= 2)
        assert follower.latest()[0] == "v1"

        late = CheckpointFollower(actor, "dp", OBS_SPEC, 7, loader=FakePolicy)
        late.start()  # a late joiner asks for the newest announcement
        assert wait(lambda: late.latest() is not None) and late.latest()[0] == "v1"
        follower.stop()
        late.stop()


class MisfitPolicy(FakePolicy):
    """A checkpoint that outputs delta actions, for a cell that takes absolute ones."""

    def check_cell(self, obs_spec, action_dim, action_space="delta") -> None:
        raise ValueError(f"policy outputs delta actions, the cell takes {action_space} ones")


def test_a_pinned_checkpoint_the_cell_cannot_run_stops_the_actor(
    procs: Procs, tmp_path: Path
) -> None:
    """The recipe pins each stage's version: one the cell refuses can never arrive, so the actor
    stops naming the reason (it waited forever before: a stage that hung, not an error)."""
    import threading
    from types import SimpleNamespace

    import pytest

    from actors.actor import _swap
    from bus.errors import ConfigError

    ep = f"tcp/127.0.0.1:{free_port()}"
    procs.store(str(tmp_path), ep)
    with (
        Bus(BusConfig(connect=(ep,)), "learner", "l0") as learner,
        Bus(BusConfig(connect=(ep,)), "actor", "a0") as actor,
    ):
        put_blob(learner, learner.keys.store_checkpoints("put"), "dp.v1", blob(1), "{}")
        follower = CheckpointFollower(
            actor, "dp", OBS_SPEC, 7, loader=MisfitPolicy, pinned="v1", action_space="absolute"
        )
        follower.start()
        assert wait(lambda: bool(follower.refused)), follower.last_error
        assert "the cell takes absolute ones" in follower.refused and follower.latest() is None
        hb = SimpleNamespace(tick=lambda *a, **k: None)
        cfg = SimpleNamespace(cell="cell-0", checkpoint_policy="dp")
        with pytest.raises(ConfigError, match="cell-0 cannot run the pinned checkpoint dp.v1"):
            _swap(SimpleNamespace(), follower, hb, threading.Event(), cfg)
        follower.stop()
