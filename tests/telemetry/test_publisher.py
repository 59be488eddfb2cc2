"""The telemetry publisher over real loopback Zenoh peers: samples arrive on
``telemetry/{scope}/{stream}``, frames as JPEG, ``emit`` never blocks and counts what it drops,
``due`` rate-limits; the bridge turns the samples into a Rerun file that Rerun's reader reads."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from bus.config import BusConfig
from bus.messages import Telemetry
from bus.session import Bus
from telemetry.actor import ActorTelemetry
from telemetry.bridge import RerunBridge
from telemetry.publisher import PublisherConfig, TelemetryPublisher
from tests.conftest import free_port


@pytest.fixture
def two_peers():
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = Bus(BusConfig(listen=(ep,)), "actor", "cell-p")
    b = Bus(BusConfig(connect=(ep,)), "viewer", "viewer-p")
    deadline = time.monotonic() + 10
    while ("actor", "cell-p") not in b.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def collect(bus: Bus) -> tuple[list[tuple[str, Telemetry]], threading.Event]:
    got: list[tuple[str, Telemetry]] = []
    event = threading.Event()
    bus.subscribe(
        bus.keys.telemetry_all(), Telemetry, lambda k, t: (got.append((k, t)), event.set())
    )
    return got, event


def wait_until(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.02)
    return pred()


def test_samples_arrive_with_jpeg_frames(two_peers) -> None:
    a, b = two_peers
    got, _ = collect(b)
    time.sleep(0.3)  # the subscription reaches the publisher's side
    pub = TelemetryPublisher(a, "cell-p", PublisherConfig(max_image_side=32))
    tel = ActorTelemetry(pub, cameras=("agentview",))
    image = np.random.default_rng(0).integers(0, 255, (84, 84, 3), dtype=np.uint8)
    tel.begin("ep-1", "v1")
    for i in range(5):
        obs = {
            "robot0_eef_pos": np.array([0.1, 0.2, 1.0 + i], np.float32),
            "robot0_eef_quat": np.array([0, 0, 0, 1], np.float32),
            "agentview_image": image,
        }
        tel.step(i + 1, obs, np.full(7, 0.5, np.float32))
    tel.end("ep-1", 5, True, 0.5)
    assert wait_until(
        lambda: {k.rsplit("/", 1)[-1] for k, _ in got} >= {"policy", "step", "camera", "episode"}
    )
    by_stream = {k.rsplit("/", 1)[-1]: t for k, t in got}
    cam = by_stream["camera"]
    assert "agentview.jpg" in cam.arrays and cam.arrays["agentview.jpg"][:2].tolist() == [255, 216]
    assert by_stream["episode"].arrays["eef_path"].shape == (5, 3)
    assert by_stream["episode"].scalars["success"] == 1.0 and by_stream["policy"].text == "v1"
    assert all(k.startswith("autoil/default/telemetry/cell-p/") for k, _ in got)
    tel.close()


def test_emit_never_blocks_and_counts_drops(two_peers) -> None:
    a, _ = two_peers
    pub = TelemetryPublisher(a, "cell-p", PublisherConfig(capacity=8, stats_every_s=0))
    big = {"x": np.zeros(50_000, np.float32)}
    t0 = time.perf_counter()
    for _ in range(2000):
        pub.emit("step", arrays=big)
    per_emit_s = (time.perf_counter() - t0) / 2000
    pub.close()
    s = pub.stats()
    assert per_emit_s < 2e-3, per_emit_s  # loose (shared CI cores); measured: bench/RESULTS.md
    assert s["dropped"] > 0 and s["sent"] + s["dropped"] <= 2000, s
    assert pub.due("camera", 10.0) and not pub.due("camera", 10.0)
    assert pub.stats()["rate_limited"] == 1


def test_bridge_writes_a_recording_rerun_reads(two_peers, tmp_path: Path) -> None:
    a, b = two_peers
    rrd = tmp_path / "b.rrd"
    rec = rr.RecordingStream("autoil", recording_id="fleet-b")
    rec.set_sinks(rr.FileSink(str(rrd)))
    bridge = RerunBridge(rec)
    bridge.attach(b)
    time.sleep(0.3)
    pub = TelemetryPublisher(a, "learner-p")
    for step in range(3):
        pub.emit("train", scalars={"losses/train": 1.0 / (step + 1), "charts/lr": 1e-4})
    pub.emit("success_rates", scalars={"cell/cell-p/v1/rate": 0.5}, scope="success-p")
    pub.emit("camera", scope="cell-p", images={"agentview": np.zeros((16, 16, 3), np.uint8)})
    pub.emit(
        "episode",
        scope="cell-p",
        text="ep-9",
        arrays={"eef_path": np.zeros((4, 3), np.float32)},
        scalars={"success": 0.0},
    )
    assert wait_until(lambda: (bridge.pump(0.05), bridge.logged)[1] >= 6)
    pub.close()
    bridge.finish()
    rec.flush()
    rec.disconnect()
    reader = RrdReader(rrd)
    assert [r.recording_id for r in reader.recordings()] == ["fleet-b"] and reader.blueprints()
    entities = set(reader.stream().collect().schema().entity_paths())
    assert {
        "/telemetry/learner-p/train/losses/train",
        "/telemetry/success-p/success_rates/cell/cell-p/v1/rate",
        "/telemetry/cell-p/camera/agentview",
        "/telemetry/cell-p/episode/eef_path",
    } <= entities, sorted(entities)
    assert bridge.layout.cells == {"cell-p": {"agentview"}}
    assert bridge.layout.learners == {"learner-p"} and bridge.layout.success == {"success-p"}
