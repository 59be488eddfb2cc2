"""Telemetry overhead on the actor loop: steps/s with telemetry off vs on, side by side.

The loop is ``actors.runner.run_episode`` with recording on and the chunk pipe feeding a spool on
disk (as in ``actor_overhead.py``), replaying the recorded actions of scripted Lift
demonstrations. "on" adds the actor's telemetry hook (``telemetry.actor.ActorTelemetry``, default
rates: pose/action 20 Hz, frames 5 Hz, JPEG) publishing on a real Zenoh peer session, with a
real subscriber in another process (``autoil viewer --save``, which bridges every sample into a
Rerun file). "every step" sends a pose/action sample and every camera frame after every step
(the cost ceiling, not a setting anyone should use). Every episode runs in each mode back to back
(order alternating by repeat): the median of these paired ratios is robust to the load of a shared
machine drifting; the pooled steps/s and the process CPU time per step are printed too.
Target: on >= 0.95 x off.

Run: ``.venv/bin/python bench/telemetry_overhead.py [--episodes 3] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from actor_overhead import ReplayPolicy, scripted_actions  # noqa: E402  (bench/ is sys.path[0])


class Loop:
    """The actor loop of one mode (telemetry off / on / every step), episode by episode."""

    def __init__(self, spool_dir: Path, tel):
        from actors.recorder import ChunkPipe, EpisodeRecorder
        from actors.spool import Spool

        class SpoolOnly:
            def __init__(self, spool: Spool):
                self.spool = spool

            def put(self, chunk) -> None:
                self.spool.append(chunk)

        self.spool = Spool(spool_dir)
        self.pipe = ChunkPipe(SpoolOnly(self.spool))
        self.rec = EpisodeRecorder(self.pipe, chunk_steps=50)
        self.tel = tel
        self.steps, self.wall_s, self.cpu_s = 0, 0.0, 0.0

    def episode(self, cell, seed: int, actions) -> float:
        """Run one episode; returns its steps/s (also summed into the totals)."""
        from actors.runner import EpisodeLimits, run_episode
        from bus.messages import EpisodeMeta

        cell.reset(seed=seed)
        eid = f"bench-{os.getpid()}-{time.time_ns()}"
        self.rec.begin(eid)
        limits = EpisodeLimits(
            max_steps=len(actions), n_action_steps=1, n_obs_steps=1, success_steps=0
        )
        t0, c0 = time.perf_counter(), time.process_time()
        if self.tel is not None:
            self.tel.begin(eid, "bench")
        out = run_episode(cell, ReplayPolicy(actions), self.rec, limits, telemetry=self.tel)
        if self.tel is not None:
            self.tel.end(eid, out.n_steps, out.env_success, out.wall_s)
        self.rec.finish(
            EpisodeMeta(
                episode_id=eid, task="Lift", cell="bench", source="human", n_steps=out.n_steps
            ),
            None,
        )
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        self.steps, self.wall_s, self.cpu_s = (
            self.steps + out.n_steps,
            self.wall_s + wall,
            self.cpu_s + cpu,
        )
        return out.n_steps / wall

    def close(self) -> None:
        self.pipe.close()
        self.spool.close()


def start_viewer(ep: str, out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "autoil.cli", "viewer", "--save", str(out), "--connect", ep],
        cwd=REPO,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    while "recording" not in (line := proc.stdout.readline()):
        if not line and proc.poll() is not None:
            raise RuntimeError("autoil viewer did not start")
    return proc


def measure(
    bus, label: str, cameras: tuple[str, ...], n_episodes: int, repeats: int, tmp: Path
) -> None:
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
    from telemetry.actor import ActorTelemetry, ActorTelemetryConfig
    from telemetry.publisher import TelemetryPublisher

    episodes = scripted_actions(cameras, n_episodes)
    cell = RobosuiteCell(SimCellConfig(task="Lift", cameras=cameras))
    modes = {
        "off": None,
        "on": ActorTelemetry(TelemetryPublisher(bus, "bench-cell"), cameras),
        "every step": ActorTelemetry(
            TelemetryPublisher(bus, "bench-cell-max"),
            cameras,
            ActorTelemetryConfig(step_hz=1e6, image_hz=1e6),
        ),
    }
    warm = Loop(tmp / f"{label}-warm", None)
    warm.episode(cell, *episodes[0])
    warm.close()
    loops = {m: Loop(tmp / f"{label}-{m}", tel) for m, tel in modes.items()}
    ratios: dict[str, list[float]] = {"on": [], "every step": []}
    for r in range(repeats):  # each episode in every mode back to back: paired samples
        for seed, actions in episodes:
            order = list(modes) if r % 2 == 0 else list(reversed(modes))
            rate = {m: loops[m].episode(cell, seed, actions) for m in order}
            for m in ratios:
                ratios[m].append(rate[m] / rate["off"])
    cell.close()
    off = loops["off"]
    for m in ("on", "every step"):
        lp = loops[m]
        lp.tel.close()
        print(
            f"{label}: telemetry {m}: {lp.steps / lp.wall_s:.1f} steps/s vs off "
            f"{off.steps / off.wall_s:.1f} steps/s (pooled ratio "
            f"{(lp.steps / lp.wall_s) / (off.steps / off.wall_s):.3f}); median of "
            f"{len(ratios[m])} paired episode ratios {statistics.median(ratios[m]):.3f} "
            f"(quartiles {statistics.quantiles(ratios[m], n=4)[0]:.3f}.."
            f"{statistics.quantiles(ratios[m], n=4)[2]:.3f}; target >= 0.95); process CPU per "
            f"step {1e3 * lp.cpu_s / lp.steps:.2f} ms vs off {1e3 * off.cpu_s / off.steps:.2f} "
            f"ms; samples sent {lp.tel.pub.sent}, dropped {lp.tel.pub.dropped}",
            flush=True,
        )
    for lp in loops.values():
        lp.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--repeats", type=int, default=4)
    args = p.parse_args()
    from bus.config import BusConfig
    from bus.session import Bus
    from tests.conftest import free_port

    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, {platform.processor() or 'cpu'}",
        flush=True,
    )
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        tempfile.TemporaryDirectory() as tmp,
        Bus(BusConfig(listen=(ep,)), "actor", "bench") as bus,
    ):
        viewer = start_viewer(ep, Path(tmp) / "bench.rrd")
        try:
            deadline = time.monotonic() + 20
            while not any(r == "viewer" for r, _ in bus.alive()) and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(0.5)  # the viewer's subscription reaches this session
            for label, cams in (
                ("low-dim", ()),
                ("2 cameras 84x84", ("agentview", "robot0_eye_in_hand")),
            ):
                measure(bus, label, cams, args.episodes, args.repeats, Path(tmp))
        finally:
            viewer.terminate()
            out, _ = viewer.communicate(timeout=60)
            print(f"subscriber: {out.strip().splitlines()[-1] if out.strip() else 'no output'}")


if __name__ == "__main__":
    main()
