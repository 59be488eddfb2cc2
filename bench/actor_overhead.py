"""Actor overhead and scaling, measured side by side in one run.

1. Overhead: steps/s of the actor loop (``actors.runner.run_episode`` with recording on and the
   chunk pipe feeding a spool on disk; telemetry off) over raw ``env.step`` steps/s, for the same
   env, seeds and actions. The actions are the recorded actions of scripted Lift demonstrations,
   replayed by a trivial policy, so the ratio isolates the actor's own cost (observation
   conversion, sim-state capture, recording, chunking, spooling). Raw and actor runs alternate;
   the medians are compared. Low-dim, and with two 84x84 cameras (cheap render).
2. Scaling: aggregate actor-loop steps/s of two actor processes (spawned, one env each) over one.

Run: ``.venv/bin/python bench/actor_overhead.py [--episodes 3] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")


class ReplayPolicy:
    """Plays back a fixed action sequence, one action per step."""

    def __init__(self, actions: np.ndarray):
        self.actions, self.i = actions, 0

    def reset(self) -> None:
        self.i = 0

    def predict_action(self, obs_history: list) -> np.ndarray:
        a = self.actions[min(self.i, len(self.actions) - 1)]
        self.i += 1
        return a[None]


def scripted_actions(cameras: tuple[str, ...], episodes: int) -> list[tuple[int, np.ndarray]]:
    from actors.demonstrators import DemoConfig, make_demonstrator, run_demo_episode
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    cell = RobosuiteCell(SimCellConfig(task="Lift", cameras=cameras))
    out = []
    for i in range(episodes):
        demo = make_demonstrator("Lift", DemoConfig(seed=i))
        roll = run_demo_episode(cell, demo, np.random.default_rng(i), seed=i)
        out.append((i, roll.actions.astype(np.float32)))
    cell.close()
    return out


def raw_steps_per_s(cell, episodes: list[tuple[int, np.ndarray]]) -> float:
    steps, busy = 0, 0.0
    for seed, actions in episodes:
        cell.reset(seed=seed)
        env = cell.env
        t0 = time.perf_counter()
        for a in actions:
            env.step(a.astype(np.float64))
        busy += time.perf_counter() - t0
        steps += len(actions)
    return steps / busy


def actor_steps_per_s(cell, episodes: list[tuple[int, np.ndarray]], spool_dir: Path) -> float:
    from actors.delivery import Deliverer  # noqa: F401  (the spool's real consumer, not started)
    from actors.recorder import ChunkPipe, EpisodeRecorder
    from actors.runner import EpisodeLimits, run_episode
    from actors.spool import Spool
    from bus.messages import EpisodeMeta

    class SpoolOnly:
        def __init__(self, spool: Spool):
            self.spool = spool

        def put(self, chunk) -> None:
            self.spool.append(chunk)

    steps, busy = 0, 0.0
    with Spool(spool_dir) as spool:
        pipe = ChunkPipe(SpoolOnly(spool))
        rec = EpisodeRecorder(pipe, chunk_steps=50)
        for k, (seed, actions) in enumerate(episodes):
            cell.reset(seed=seed)
            eid = f"bench-{os.getpid()}-{time.time_ns()}-{k}"
            rec.begin(eid)
            limits = EpisodeLimits(
                max_steps=len(actions), n_action_steps=1, n_obs_steps=1, success_steps=0
            )
            t0 = time.perf_counter()
            out = run_episode(cell, ReplayPolicy(actions), rec, limits)
            rec.finish(
                EpisodeMeta(
                    episode_id=eid, task="Lift", cell="bench", source="human", n_steps=out.n_steps
                ),
                None,
            )
            busy += time.perf_counter() - t0
            steps += out.n_steps
        pipe.close()
    return steps / busy


def overhead(cameras: tuple[str, ...], n_episodes: int, repeats: int) -> dict[str, float]:
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    episodes = scripted_actions(cameras, n_episodes)
    cell = RobosuiteCell(SimCellConfig(task="Lift", cameras=cameras))
    raw, actor = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            raw.append(raw_steps_per_s(cell, episodes))
            actor.append(actor_steps_per_s(cell, episodes, Path(tmp) / f"spool{r}"))
    cell.close()
    return {
        "raw": statistics.median(raw),
        "actor": statistics.median(actor),
        "ratio": statistics.median(actor) / statistics.median(raw),
    }


def _worker(args: tuple[tuple[str, ...], list, str]) -> tuple[int, float, float]:
    cameras, episodes, spool = args
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig

    cell = RobosuiteCell(SimCellConfig(task="Lift", cameras=cameras))
    actor_steps_per_s(cell, episodes[:1], Path(spool) / "warm")  # warm-up (JIT, caches)
    t0 = time.perf_counter()
    rate = actor_steps_per_s(cell, episodes, Path(spool) / "run")
    elapsed = time.perf_counter() - t0
    cell.close()
    return sum(len(a) for _, a in episodes), elapsed, rate


def scaling(cameras: tuple[str, ...], n_episodes: int) -> dict[str, float]:
    episodes = scripted_actions(cameras, n_episodes)
    ctx = mp.get_context("spawn")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (1, 2):
            with ctx.Pool(n) as pool:
                results = pool.map(
                    _worker, [(cameras, episodes, f"{tmp}/{n}-{i}") for i in range(n)]
                )
            out[f"{n}_procs_steps_per_s"] = sum(r[2] for r in results)
    out["speedup"] = out["2_procs_steps_per_s"] / out["1_procs_steps_per_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    for label, cams in (("low-dim", ()), ("2 cameras 84x84", ("agentview", "robot0_eye_in_hand"))):
        r = overhead(cams, args.episodes, args.repeats)
        print(
            f"overhead {label}: raw env.step {r['raw']:.1f} steps/s, actor loop {r['actor']:.1f} "
            f"steps/s, ratio {r['ratio']:.3f} (target >= 0.95)"
        )
    for label, cams in (("low-dim", ()), ("2 cameras 84x84", ("agentview", "robot0_eye_in_hand"))):
        s = scaling(cams, args.episodes)
        print(
            f"scaling {label}: 1 process {s['1_procs_steps_per_s']:.1f} steps/s, 2 processes "
            f"{s['2_procs_steps_per_s']:.1f} steps/s aggregate, {s['speedup']:.2f}x (target >= 1.8)"
        )


if __name__ == "__main__":
    main()
