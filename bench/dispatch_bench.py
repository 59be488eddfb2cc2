"""The fleet recipe's dispatcher (autoil.recipe.dispatch) under load: one stage of N trials on K
synthetic cells whose "episode" is a sleep (no physics), over real Zenoh on loopback.

    .venv/bin/python bench/dispatch_bench.py [--trials 2000] [--cells 64 128] [--episode-s 0.2]
                                             [--churn-s 3] [--lease-s 2]

The conductor's side is the real Dispatcher in this process (its queryable, heartbeat
subscription and tick loop); the cells run in 4 worker processes (one Zenoh session each, a
thread per cell) that ask ``recipe/lease/<cell>`` for a trial, "run" it for ``--episode-s``
(+-50 %, seeded), say it finished, and heartbeat with their instance and trial every 0.5 s. A
finished trial counts as committed at once (the store is not what is measured). Churn: every
``--churn-s`` seconds one random cell vanishes mid-trial (no more requests or heartbeats: its
lease must expire, ``--lease-s``) and comes back as a new process (a new instance) one lease
later. Printed per cell count: trials/s through the conductor, the ideal rate (cells /
episode length), lease expiries and re-dispatches, request latency p50/p99 at the cells, and the
conductor process's CPU (user + system seconds over the stage's wall time).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO)]

WORKERS = 4


def _cells_worker(
    endpoint: str, cells: list[str], episode_s: float, churn: dict, stop: object, out: object
) -> None:
    from bus.config import BusConfig
    from bus.errors import BusError
    from bus.messages import CellOffer, Heartbeat, LeaseReply, LeaseRequest
    from bus.session import Bus

    bus = Bus(BusConfig(connect=(endpoint,)), "actor", f"bench-{os.getpid()}")
    lat: list[float] = []
    done = [0]
    lock = threading.Lock()

    def cell_loop(cell: str, seed: int) -> None:
        rng = random.Random(seed)
        gen = 0
        state = {"instance": f"{os.getpid()}-{cell}-{gen}", "trial": ""}
        send = bus.publisher(bus.keys.heartbeat("actor", cell), best_effort=True)
        alive = threading.Event()
        alive.set()

        def beat() -> None:
            seq = 0
            while not stop.is_set():  # type: ignore[attr-defined]
                if alive.is_set():
                    seq += 1
                    send(
                        Heartbeat(
                            role="actor",
                            node_id=cell,
                            seq=seq,
                            interval_s=0.5,
                            unix_ns=time.time_ns(),
                            state="running" if state["trial"] else "ready",
                            info=dict(state),
                        )
                    )
                time.sleep(0.5)

        threading.Thread(target=beat, daemon=True).start()
        finished = ""
        while not stop.is_set():  # type: ignore[attr-defined]
            offer = CellOffer(
                cell=cell,
                instance=state["instance"],
                task="Lift",
                action_space="delta",
                horizon=400,
            )
            t0 = time.perf_counter()
            try:
                reply = bus.query(
                    bus.keys.recipe_lease(cell),
                    LeaseRequest(offer=offer, finished=finished),
                    LeaseReply,
                    timeout_s=5.0,
                )
            except BusError:
                time.sleep(0.2)
                continue
            with lock:
                lat.append(time.perf_counter() - t0)
            finished = ""
            if reply.refused:
                time.sleep(0.5)
                continue
            if reply.trial is None:
                time.sleep(min(reply.wait_s, 0.2))
                continue
            state["trial"] = reply.trial.trial_id
            time.sleep(episode_s * rng.uniform(0.5, 1.5))
            if churn.get(cell, 0) > gen:  # this cell "dies" mid-trial, back one lease later
                gen = churn[cell]
                alive.clear()
                time.sleep(churn["lease_s"] * 1.5)
                state.update(instance=f"{os.getpid()}-{cell}-{gen}", trial="")
                alive.set()
                continue
            finished, state["trial"] = reply.trial.trial_id, ""
            with lock:
                done[0] += 1

    threads = [
        threading.Thread(target=cell_loop, args=(c, i), daemon=True) for i, c in enumerate(cells)
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    out.put((lat, done[0]))  # type: ignore[attr-defined]
    bus.close()


def run_stage(
    n_trials: int, n_cells: int, episode_s: float, churn_s: float, lease_s: float
) -> dict:
    from autoil.recipe.dispatch import Dispatcher
    from bus.config import BusConfig, free_port
    from bus.messages import Trial
    from bus.session import Bus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusConfig(listen=(endpoint,)), "recipe", "recipe-bench")
    d = Dispatcher(bus, lease_s=lease_s)
    trials = [
        Trial(
            trial_id=f"eval-0-{100_000 + i}",
            run_id="bench",
            stage="eval-0",
            seed=100_000 + i,
            policy="learned",
            source="evaluation",
            checkpoint_policy="dp",
            version="v1",
            horizon=400,
        )
        for i in range(n_trials)
    ]
    d.open_stage("eval-0", trials, lambda _o, _t: "")
    cells = [f"cell-{i:03d}" for i in range(n_cells)]
    ideal_s = n_trials / (n_cells / episode_s)
    stop_at = time.time() + 30 + 4 * ideal_s
    manager = mp.Manager()
    churn = manager.dict({"lease_s": lease_s})
    stop, out = manager.Event(), manager.Queue()
    procs = [
        mp.Process(
            target=_cells_worker,
            args=(endpoint, cells[w::WORKERS], episode_s, churn, stop, out),
            daemon=True,
        )
        for w in range(WORKERS)
    ]
    for p in procs:
        p.start()
    while not d.live_cells() or len(d.live_cells()) < n_cells:  # everyone has asked once
        if time.time() > stop_at:
            raise SystemExit("the cells never all joined")
        d.tick({})
        time.sleep(0.05)
    cpu0, t0 = os.times(), time.monotonic()
    rng, next_churn, churned = random.Random(0), time.monotonic() + churn_s, 0
    left = n_trials
    while left:
        committed = {k: t.cell for k, t in d.trials.items() if t.state == "delivering"}
        left = d.tick(committed)
        d.take_events()
        if churn_s and time.monotonic() > next_churn:
            victim = rng.choice(cells)
            churn[victim] = churn.get(victim, 0) + 1
            churned += 1
            next_churn += churn_s
        if time.time() > stop_at:
            raise SystemExit(f"stage did not finish: {left} trials left")
        time.sleep(0.05)
    wall = time.monotonic() - t0
    cpu1 = os.times()
    cpu = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    stats = dict(d.stats)
    reissued = d.reissued()
    placement = d.placement()
    stop.set()  # the cells stop; collect their request latencies
    lat: list[float] = []
    for _ in procs:
        got, _n = out.get(timeout=60)
        lat += got
    for p in procs:
        p.join(30)
    d.close()
    bus.close()
    manager.shutdown()
    lat.sort()
    return {
        "cells": n_cells,
        "trials": n_trials,
        "wall_s": wall,
        "trials_per_s": n_trials / wall,
        "ideal_per_s": n_cells / episode_s,
        "expired": stats["expired"],
        "reissued": reissued,
        "churned": churned,
        "requests": stats["requests"],
        "conductor_cpu": cpu / wall,
        "cells_used": len(placement),
        "p50_ms": 1e3 * lat[len(lat) // 2],
        "p99_ms": 1e3 * lat[int(len(lat) * 0.99)],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=2000)
    p.add_argument("--cells", type=int, nargs="+", default=[64, 128])
    p.add_argument("--episode-s", type=float, default=0.2)
    p.add_argument("--churn-s", type=float, default=3.0)
    p.add_argument("--lease-s", type=float, default=2.0)
    a = p.parse_args(argv)
    mp.set_start_method("spawn", force=True)
    print(
        f"dispatch bench: {a.trials} trials, episode {a.episode_s} s (+-50 %), one cell dies "
        f"every {a.churn_s} s (lease {a.lease_s} s); {os.cpu_count()} CPUs"
    )
    print(
        "| cells | trials/s | ideal/s | wall s | expired leases | re-dispatched | churn events "
        "| requests | request p50 / p99 ms | conductor CPU |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k in a.cells:
        r = run_stage(a.trials, k, a.episode_s, a.churn_s, a.lease_s)
        print(
            f"| {k} | {r['trials_per_s']:.0f} | {r['ideal_per_s']:.0f} | {r['wall_s']:.1f} | "
            f"{r['expired']} | {r['reissued']} | {r['churned']} | {r['requests']} | "
            f"{r['p50_ms']:.1f} / {r['p99_ms']:.1f} | "
            f"{100 * r['conductor_cpu']:.0f} % of one core |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
