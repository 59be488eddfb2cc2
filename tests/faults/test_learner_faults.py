"""The learner killed (SIGKILL) mid-training: actors keep the last good policy; the restarted
learner serves its last announced checkpoint again, resumes the interrupted request from its
last training snapshot when it is asked again, and announces the result (signed)."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import pytest

from actors.checkpoints import CheckpointFollower
from bus.config import BusConfig
from bus.messages import TrainRequest, TrainResult
from bus.session import Bus
from bus.signing import Verifier, generate_keypair
from episodes import store_client as sc
from tests.actors.test_checkpoint_follower import FakePolicy, wait
from tests.conftest import Procs, free_port, readline_by
from tests.learner.test_service import TINY, autoil

OBS = {
    "robot0_eef_pos": ((3,), "float32"),
    "robot0_eef_quat": ((4,), "float32"),
    "robot0_gripper_qpos": ((2,), "float32"),
    "object": ((10,), "float32"),
}


class AnyCell(FakePolicy):
    def check_cell(self, obs_spec, action_dim, action_space="delta") -> None:
        pass


def ask(bus: Bus, rid: str, rnd: int, steps: int, mode: str = "scratch") -> threading.Event:
    done = threading.Event()
    bus.subscribe(
        bus.keys.train_result(rid),
        TrainResult,
        lambda _k, r: (done.__setattr__("result", r), done.set()),
    )
    ack = bus.query(
        bus.keys.train_request(),
        TrainRequest(request_id=rid, policy="tiny-lift", round=rnd, mode=mode, steps=steps),
        TrainResult,
        timeout_s=30,
    )
    assert ack.ok, ack
    return done


@pytest.mark.long  # ~90 s; make test-faults runs it (tests/learner covers training resume)
def test_learner_killed_mid_training(procs: Procs, tmp_path: Path, record) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    priv, pub = generate_keypair(tmp_path / "keys")
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        TINY.replace("log_every = 2", "log_every = 10\ncheckpoint_every = 40\nnum_threads = 1")
        + f'signing_key = "{priv}"\n'
    )
    procs.store(str(tmp_path / "store"), ep)
    demo = autoil(
        "demo",
        "--env",
        "Lift",
        "--episodes",
        "2",
        "--connect",
        ep,
        "--spool",
        str(tmp_path / "demo-spool"),
    )
    assert demo.returncode == 0, demo.stderr[-2000:]
    learner_args = (
        "-m",
        "autoil.cli",
        "learner",
        "--config",
        str(cfg),
        "--work-dir",
        str(tmp_path / "learner"),
        "--connect",
        ep,
    )
    learner = procs.start(*learner_args, wait_for="serving")
    with Bus(BusConfig(connect=(ep,)), "actor", "a-f") as bus:
        wait(lambda: ("learner", "learner-t") in bus.alive(), 30)
        follower = CheckpointFollower(
            bus, "tiny-lift", OBS, 7, loader=AnyCell, verifier=Verifier.from_file(pub)
        )
        follower.start()
        r1 = ask(bus, "req-1", 0, 4)
        assert r1.wait(240) and r1.result.ok, getattr(r1, "result", None)
        v1 = r1.result.version
        assert wait(lambda: follower.latest() is not None, 30) and follower.latest()[0] == v1
        ask(bus, "req-2", 1, 200)
        deadline, m = time.monotonic() + 240, None
        while line := readline_by(learner, deadline):  # kill it once a training snapshot exists
            m = re.search(r"req-2: step (\d+)/", line)
            if m and int(m.group(1)) >= 60:
                break
        assert m and int(m.group(1)) >= 60, "the learner never reached step 60 of req-2"
        learner.kill()
        learner.wait(10)
        killed_at = int(m.group(1))
        time.sleep(1.0)
        assert follower.latest()[0] == v1, "the actor lost its last good policy"
        learner = procs.start(*learner_args, wait_for="serving")
        late = CheckpointFollower(
            bus, "tiny-lift", OBS, 7, loader=AnyCell, verifier=Verifier.from_file(pub)
        )
        late.start()  # the restarted learner serves its last announcement again
        assert wait(lambda: late.latest() is not None, 30), late.last_error
        assert late.latest()[0] == v1
        r2 = ask(bus, "req-2", 1, 200)  # the conductor asks again: same request, same run dir
        assert r2.wait(300) and r2.result.ok, getattr(r2, "result", None)
        assert wait(lambda: follower.latest()[0] == r2.result.version, 60)
        follower.stop()
        late.stop()
        announced = [v1, r2.result.version]  # what the store lists of them, for the record
        listed = {c["version"] for c in sc.list_checkpoints(bus)}
        in_store = [v for v in announced if v in listed]
        assert in_store == announced, (announced, sorted(listed))
    steps_after, deadline = [], time.monotonic() + 60  # its log up to the announcement
    while "stored and announced" not in (line := readline_by(learner, deadline)) and line:
        if m := re.search(r"req-2: step (\d+)/", line):
            steps_after.append(int(m.group(1)))
    assert "stored and announced" in line, "the restarted learner never logged its announcement"
    resumed_from = min(steps_after) - 10  # log_every = 10
    assert 40 <= resumed_from <= killed_at, (killed_at, steps_after[:3])
    record(
        "learner",
        "learner SIGKILLed mid-training",
        f"store + learner processes; round 0 trained and announced (signed); round 1 (200 steps, "
        f"snapshots every 40) killed at step {killed_at}; learner restarted, request re-sent",
        "the actor kept v1 throughout; the restarted learner served v1 again to a late joiner, "
        f"resumed round 1 from its snapshot at step {resumed_from} and announced v2 (signed), "
        f"which the actor swapped in; {len(in_store)} of the {len(announced)} announced "
        "checkpoints listed by the store (no episodes at stake: acked/present count episodes)",
    )
