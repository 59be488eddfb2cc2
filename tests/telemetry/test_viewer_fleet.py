"""A short real fleet on loopback with ``autoil viewer --save t.rrd``: store, success service,
learner, an actor with ``--telemetry`` and a camera; the file is read back with Rerun's own
reader and holds the camera, trajectory, success-rate and loss entities and a blueprint. The
same fleet's ``autoil status --watch`` dashboard shows the cell, the learner and the store."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from rerun.chunk import RrdReader

from bus.config import BusConfig
from bus.messages import Telemetry, TrainRequest, TrainResult
from bus.session import Bus
from tests.conftest import REPO, Procs, free_port, wait_for

FLEET = """
[actor]
cameras = ["agentview"]
horizon = 30  # what is checked is telemetry, not lifting: short episodes (~70 steps to lift)
[success.stationarity]
publish_every_s = 0.5
[policy]
name = "tiny-lift"
down_dims = [16, 32]
diffusion_step_embed_dim = 16
sampler = "ddim"
num_inference_steps = 2
[train]
steps = 4
batch_size = 16
lr_warmup_steps = 2
log_every = 1
[data]
mixture = "aggregate"
[learner]
node_id = "learner-t"
"""


def wait_alive(bus: Bus, wanted: set[tuple[str, str]], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not wanted <= set(bus.alive()) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert wanted <= set(bus.alive()), f"never alive: {wanted - set(bus.alive())}"


def train(bus: Bus) -> TrainResult:
    done, results = threading.Event(), []
    bus.subscribe(
        bus.keys.train_result("req-t"), TrainResult, lambda _k, r: (results.append(r), done.set())
    )
    ack = bus.query(
        bus.keys.train_request(),
        TrainRequest(request_id="req-t", policy="tiny-lift", round=0),
        TrainResult,
        timeout_s=30,
    )
    assert ack.ok, ack
    assert done.wait(120), "no train result"
    return results[0]


def test_viewer_saves_fleet_telemetry_and_status_watch_shows_it(
    procs: Procs, tmp_path: Path
) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(FLEET)
    rrd = tmp_path / "t.rrd"
    procs.store(str(tmp_path / "store"), ep)
    viewer = procs.start(
        "-m",
        "autoil.cli",
        "viewer",
        "--save",
        str(rrd),
        "--run-id",
        "t",
        "--connect",
        ep,
        wait_for="recording",
    )
    procs.start(
        "-m",
        "autoil.cli",
        "success",
        "--detector",
        "Lift=env",
        "--connect",
        ep,
        "--config",
        str(cfg),
        wait_for="tagging",
    )
    procs.learner(str(cfg), str(tmp_path / "learner"), ep, timeout_s=60)
    # collects until stopped: the first episode ends (its path, its tag) before the dashboard
    # looks, and the cell is still collecting however long the dashboard takes
    actor = procs.start(
        "-m",
        "autoil.cli",
        "actor",
        "--cell",
        "cell-t",
        "--env",
        "Lift",
        "--episodes",
        "0",
        "--telemetry",
        "--config",
        str(cfg),
        "--connect",
        ep,
        "--spool",
        str(tmp_path / "spool"),
        wait_for="episode 1 ",
        timeout_s=90,
    )
    watch = subprocess.run(  # while the cell collects its next episodes
        [
            sys.executable,
            "-m",
            "autoil.cli",
            "status",
            "--watch",
            "--count",
            "3",
            "--interval",
            "1",
            "--connect",
            ep,
        ],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=60,
    )
    actor.send_signal(signal.SIGTERM)  # finishes its episode, delivers, exits 0
    assert actor.wait(90) == 0, actor.stdout.read()[-3000:]
    with Bus(BusConfig(connect=(ep,)), "test", "t") as bus:
        rates: list[Telemetry] = []  # the success service's rate samples that cover cell-t
        bus.subscribe(
            bus.keys.telemetry("success-0", "success_rates"),
            Telemetry,
            lambda _k, t: (
                rates.append(t) if any(k.startswith("cell/cell-t/") for k in t.scalars) else None
            ),
        )
        wait_alive(bus, {("learner", "learner-t"), ("success", "success-0")}, 30)
        assert train(bus).ok
        # the viewer, subscribed all along, gets them as this process does: two more rate
        # samples after the train result (published every 0.5 s) and the last ones are in
        n = len(rates)
        wait_for(lambda: len(rates) >= n + 2, 30, "cell-t's success rates after training")
    viewer.send_signal(signal.SIGTERM)
    out, _ = viewer.communicate(timeout=30)
    assert viewer.returncode == 0, out[-3000:]

    reader = RrdReader(rrd)
    [entry] = reader.recordings()
    assert entry.recording_id == "default-t"
    assert reader.blueprints(), "no blueprint in the file"
    entities = set(reader.stream().collect().schema().entity_paths())
    for wanted in (
        "/telemetry/cell-t/camera/agentview",
        "/telemetry/cell-t/episode/eef_path",
        "/telemetry/cell-t/step/eef_pos",
        "/telemetry/cell-t/step/action",
        "/telemetry/learner-t/train/losses/train",
        "/telemetry/store-0/store/episodes",
    ):
        assert wanted in entities, (wanted, sorted(entities))
    assert any(
        e.startswith("/telemetry/success-0/success_rates/cell/cell-t/") and e.endswith("/rate")
        for e in entities
    ), sorted(entities)

    assert watch.returncode == 0, watch.stderr[-2000:]
    screen = watch.stdout
    rows = [line.split() for line in screen.splitlines() if line.startswith("cell-t ")]
    assert any(r[1] == "yes" for r in rows), screen[-3000:]  # the cell is alive ...
    # ... and collecting: a step of the episode loop, not starting, silent or stalled
    assert any(r[2] in ("running", "ready", "resetting", "recording") for r in rows), screen[-3000:]
    for text in ("learner learner-t", "store store-0", "episodes/s", "open operator requests"):
        assert text in screen, screen[-3000:]
