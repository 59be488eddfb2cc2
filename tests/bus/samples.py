"""One fixed instance of every message, for golden-bytes fixtures.

Regenerate the fixtures (only on a deliberate format change, with a SCHEMA bump):
``python -m tests.bus.samples --write``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from bus import codec
from bus import messages as m

GOLDEN_DIR = Path(__file__).parent / "golden"

_META = m.EpisodeMeta(
    episode_id="ep-0001",
    task="Lift",
    cell="cell-0",
    source="human",
    n_steps=2,
    policy_version="v3",
    env_success=True,
    seed=7,
    round=1,
    run_id="run-1",
    config_hash="abc123",
    control_hz=20.0,
    operator_s=12.5,
    started_unix_ns=1_700_000_000_000_000_000,
    ended_unix_ns=1_700_000_001_000_000_000,
    extra={"note": "golden"},
)
_STEPS = m.StepBlock(
    t_ns=np.array([0, 50_000_000], dtype=np.int64),
    actions=np.array([[0.1, -0.2, 0.0, 0.0, 0.0, 0.0, -1.0], [0.0] * 7], dtype=np.float32),
    obs={
        "robot0_eef_pos": np.array([[0.1, 0.2, 0.9], [0.11, 0.2, 0.9]], dtype=np.float64),
        "agentview_image": np.arange(2 * 2 * 2 * 3, dtype=np.uint8).reshape(2, 2, 2, 3),
    },
    states=np.array([[0.0, 1.0, 2.0], [0.05, 1.0, 2.0]], dtype=np.float64),
    rewards=np.array([0.0, 1.0], dtype=np.float64),
)
_INIT = m.InitialState(
    task="Lift",
    flat_state=np.array([0.0, 1.5, -2.25]),
    model_xml="<mujoco/>",
    seed=7,
    extra={"qacc_warmstart": np.array([0.5, 0.25])},
)
_SPEC = m.PolicySpec(
    obs={"robot0_eef_pos": m.TensorSpec(shape=(3,), dtype="float32")}, action_dim=7
)
SHA = "0" * 63 + "1"
_ALARM = m.StationarityAlarm(
    scope="cell",
    scope_id="cell-0",
    policy_version="v3",
    detector="env",
    state="raised",
    baseline_successes=40,
    baseline_n=50,
    recent_successes=20,
    recent_n=50,
    z=4.2,
    rule="z>=2.33 drop>=0.1 n>=20",
    episode_id="ep-0001",
    t_unix_ns=5,
)
_RATE = m.SuccessRate(
    scope="policy", scope_id="all", policy_version="v3", successes=20, n=50, total=120
)

SAMPLES: tuple = (
    _INIT,
    _META,
    _STEPS,
    m.EpisodeChunk(episode_id="ep-0001", seq=0, final=False, steps=_STEPS),
    m.EpisodeChunk(
        episode_id="ep-0001", seq=1, final=True, steps=_STEPS, meta=_META, initial_state=_INIT
    ),
    m.IngestAck(episode_id="ep-0001", seq=1, status="incomplete", missing=(0,), reason="gap"),
    m.EpisodeCommitted(meta=_META, size_bytes=1234, sha256=SHA, committed_unix_ns=5),
    m.EpisodeQuery(
        task="Lift",
        source="human",
        round=1,
        label="success",
        run_id="run-1",
        after_unix_ns=5,
        after_episode_id="ep-0000",
        limit=10,
    ),
    m.EpisodeRow(
        episode_id="ep-0001",
        task="Lift",
        cell="cell-0",
        source="human",
        round=1,
        policy_version="v3",
        n_steps=2,
        env_success=True,
        seed=7,
        committed_unix_ns=5,
        size_bytes=1234,
        sha256=SHA,
        label="success",
        score=0.9,
        detector="env",
        run_id="run-1",
        operator_s=12.5,
        started_unix_ns=1,
        ended_unix_ns=2,
        stages="grasped=1,lifted=2",
        collection="guided-1",
        reset_target="ep-0000",
        trial="eval-1-100000",
    ),
    m.EpisodeList(rows=(), total=0),
    m.BlobRead(name="ep-0001", offset=0, length=1024),
    m.BlobChunk(name="ep-0001", offset=0, data=b"\x00\x01", total_bytes=2, sha256=SHA),
    m.BlobPut(name="dp.v3", offset=0, data=b"ab", total_bytes=2, sha256=SHA, sidecar_json="{}"),
    m.Ok(detail="fine"),
    m.ErrorReply(code="schema", message="bad"),
    m.TensorSpec(shape=(84, 84, 3), dtype="uint8"),
    _SPEC,
    m.CheckpointAnnouncement(
        policy="dp",
        version="v3",
        sha256=SHA,
        size_bytes=99,
        spec=_SPEC,
        step=100,
        round=1,
        parents=("v2",),
        t_unix_ns=5,
        signature=b"sig",
    ),
    m.TrainRequest(
        request_id="tr-1", policy="dp", round=1, mode="finetune", steps=10, params={"lr": "1e-4"}
    ),
    m.TrainResult(request_id="tr-1", ok=True, version="v4", metrics={"loss": 0.5}),
    m.Tag(
        episode_id="ep-0001",
        label="success",
        score=1.0,
        detector="env",
        latency_s=0.01,
        t_unix_ns=5,
        cell="cell-0",
        policy_version="v3",
    ),
    m.ResetPlan(
        plan_id="p-1",
        cell="cell-0",
        primitive="restore_state",
        target_id="s-1",
        target=_INIT,
        timeout_s=5.0,
        attempt=1,
        after_episode_id="ep-0001",
    ),
    m.ResetResult(
        plan_id="p-1",
        cell="cell-0",
        ok=True,
        verified=True,
        duration_s=0.5,
        details={"skill": "pick_and_place"},
    ),
    m.CellStatus(cell="cell-0", state="running", episode_id="ep-0002", policy_version="v3"),
    m.OperatorRequest(request_id="op-1", cell="cell-0", kind="reset_failed", reason="stuck"),
    m.OperatorResolution(request_id="op-1", operator="alice", seconds=42.0, note="done"),
    m.Telemetry(
        source="cell-0",
        stream="eef",
        t_ns=5,
        scalars={"x": 0.5},
        arrays={"pos": np.array([0.1, 0.2, 0.3], dtype=np.float32)},
        text="hi",
    ),
    m.Heartbeat(role="actor", node_id="cell-0", seq=3, interval_s=1.0, unix_ns=5, info={"k": "v"}),
    m.Metrics(role="learner", node_id="l-0", step=10, values={"losses/train": 0.25}),
    m.RobotObs(cell="cell-0", seq=4, t_ns=123, obs={"eef_pos": np.array([0.1, 0.2, 0.3])}),
    m.RobotActions(
        cell="cell-0",
        seq=2,
        actions=np.zeros((2, 7), np.float32),
        t_ns=np.array([10, 20], dtype=np.int64),
        obs_seq=4,
    ),
    m.RobotEStop(cell="cell-0", engage=True, reason="operator pressed stop", source="operator"),
    m.RobotEStopRelease(cell="cell-0", by="alice", reason="gripper cleared, cell checked"),
    _ALARM,
    _RATE,
    m.SuccessStatus(
        node_id="success-0",
        tagged=10,
        errors=1,
        queue_depth=0,
        overflows=0,
        rates=(_RATE,),
        alarms=(_ALARM,),
        t_unix_ns=5,
    ),
    m.OperatorQueue(
        node_id="reset-0",
        requests=(
            m.OperatorRequest(
                request_id="op-1",
                cell="cell-0",
                kind="reset_failed",
                reason="3 attempts failed",
                t_unix_ns=5,
            ),
        ),
        t_unix_ns=6,
    ),
    m.LeaseRequest(
        offer=m.CellOffer(
            cell="cell-0",
            instance="123-abcd",
            task="Lift",
            action_space="delta",
            obs_keys=("object", "robot0_eef_pos"),
            cameras=("agentview",),
            image_hw=(84, 84),
            horizon=1000,
            variant="object_mass_scale=3",
            host="host-a",
            cpu="AMD EPYC",
        ),
        finished="eval-0-100000",
        episode_id="ep-0001",
        hello=False,
        failed="",
    ),
    m.LeaseReply(
        trial=m.Trial(
            trial_id="eval-1-100001",
            run_id="run-1",
            stage="eval-1",
            seed=100001,
            policy="learned",
            source="evaluation",
            round=1,
            checkpoint_policy="dp",
            version="v3",
            horizon=400,
            success_rule="any",
            n_action_steps=8,
            lease_s=30.0,
        ),
        wait_s=0.5,
        reason="",
    ),
    m.LeaseReply(wait_s=2.0, reason="between stages"),
    m.CellOffer(cell="cell-1", instance="9-ffff", task="Lift", action_space="absolute"),
    m.Trial(
        trial_id="human-10000",
        run_id="run-1",
        stage="human",
        seed=10000,
        policy="scripted",
        source="human",
        quality=0.9,
    ),
)


def golden_path(msg: object, index: int) -> Path:
    return GOLDEN_DIR / f"{index:02d}-{type(msg).TYPE}.v{type(msg).SCHEMA}.msgpack"


def write() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for i, msg in enumerate(SAMPLES):
        golden_path(msg, i).write_bytes(codec.encode(msg))


if __name__ == "__main__":
    if "--write" in sys.argv:
        write()
        print(f"wrote {len(SAMPLES)} fixtures to {GOLDEN_DIR}")
