"""Scaling figures: collection rate vs actors, checkpoint fan-out vs actors, store ingest vs
clients.

    sudo .venv/bin/python bench/scaling.py [--parts collect fanout ingest] [--episodes 6]

1. ``collect``: episodes/s that K = 1, 2, 4 scripted Lift actors (``autoil actor``, low-dim)
   get committed into one ``autoil store`` through ``autoil router`` (plain TCP): (a) all on
   loopback, (b) across network-namespace hosts (router, store, one host per actor; needs root,
   tests/multihost/netns.py). Rate = (n - 1) / (last commit - first commit), from the store's
   commit timestamps: actor start-up is left out.
2. ``fanout``: announcement -> every follower ready (fetched in 4 MB chunks from the store,
   sha256 checked, model built) for K = 1, 2, 4, 8 follower processes on loopback
   (configs/lift_smoke.toml checkpoint; bench/checkpoint_propagation.py has the 263 MB one).
3. ``ingest``: store ingest with N = 1, 4, 16 clients at once (one Zenoh session and spool each,
   in this process, pipelined Deliverers as actors use), 200-step low-dim episodes.

Everything shares this machine's cores: compare the rows with each other, not with a fleet.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "bench")]


def _rate(listing: list[dict]) -> tuple[int, float]:
    ts = sorted(e["committed_unix_ns"] for e in listing)
    return len(ts), (len(ts) - 1) / max(1e-9, (ts[-1] - ts[0]) / 1e9)


def collect_once(lan: object | None, k: int, episodes: int, work: Path) -> tuple[int, float, float]:
    """One run of K actors; returns (episodes committed, episodes/s, wall s)."""
    from bus.config import free_port
    from tests.multihost.fleet import Fleet, Transport, autoil, store_listing
    from tests.multihost.netns import Host

    if lan is None:  # loopback: every "host" is the root namespace
        port = free_port()
        local = Host("local", "", "127.0.0.1", "")
        local.cmd = lambda argv: list(argv)  # type: ignore[method-assign]
        hosts = {n: local for n in ("router", "store", *[f"actor-{i}" for i in range(k)])}
        transport = Transport(
            "tcp",
            ["--listen", f"tcp/127.0.0.1:{port}"],
            lambda role: ["--connect", f"tcp/127.0.0.1:{port}"],
        )
    else:
        hosts = lan.hosts  # type: ignore[attr-defined]
        ip = hosts["router"].ip
        transport = Transport(
            "tcp",
            ["--config", str(REPO / "broker_cfg" / "lan-router.json5")],
            lambda role: ["--connect", f"tcp/{ip}:7447"],
        )
    fleet = Fleet(lan=None, transport=transport, work=work)  # type: ignore[arg-type]
    try:
        fleet.start(
            "router", hosts["router"], autoil("router", *transport.router_flags), "listening"
        )
        root = work / "store"
        fleet.start(
            "store",
            hosts["store"],
            autoil("store", "--root", str(root), *transport.client_flags("store")),
            "serving",
        )
        t0 = time.monotonic()
        for i in range(k):
            argv = autoil(
                "actor",
                "--cell",
                f"cell-{i}",
                "--env",
                "Lift",
                "--policy",
                "scripted",
                "--episodes",
                str(episodes),
                "--seed",
                str(1000 * i),
                "--spool",
                str(work / f"spool-{i}"),
                *transport.client_flags("actor"),
            )
            fleet.start(f"cell-{i}", hosts[f"actor-{i}"], argv)
        for i in range(k):
            assert fleet.procs[f"cell-{i}"].wait(600) == 0, fleet.tail(f"cell-{i}")
        wall = time.monotonic() - t0
        n, rate = _rate(store_listing(root))
        return n, rate, wall
    finally:
        fleet.stop()


@contextlib.contextmanager
def _store(root: str) -> Iterator[str]:
    """An ``autoil store`` process on a free loopback port; yields its endpoint."""
    import subprocess

    from bus.config import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    store = subprocess.Popen(
        [sys.executable, "-m", "autoil.cli", "store", "--root", root, "--listen", endpoint],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        while "serving" not in (store.stdout.readline() or "serving"):
            pass
        yield endpoint
    finally:
        store.terminate()
        store.wait(30)


def bench_collect(episodes: int, ks: list[int]) -> None:
    from tests.multihost.netns import NetnsLan, available

    for k in ks:
        with tempfile.TemporaryDirectory() as d:
            n, rate, wall = collect_once(None, k, episodes, Path(d))
        print(
            f"collect loopback   K={k}: {n} episodes, {rate:5.2f} episodes/s "
            f"(commit span), {wall:5.1f} s wall incl. start-up",
            flush=True,
        )
    why = available()
    if why:
        print(f"collect namespaces: skipped ({why})")
        return
    for k in ks:
        lan = NetnsLan.create(["router", "store", *[f"actor-{i}" for i in range(k)]])
        try:
            with tempfile.TemporaryDirectory() as d:
                n, rate, wall = collect_once(lan, k, episodes, Path(d))
        finally:
            lan.destroy()
        print(
            f"collect namespaces K={k}: {n} episodes, {rate:5.2f} episodes/s "
            f"(commit span), {wall:5.1f} s wall incl. start-up",
            flush=True,
        )


def bench_fanout(ks: list[int]) -> None:
    import checkpoint_propagation as cp
    import numpy as np

    from bus.config import read_toml
    from bus.messages import PolicySpec, TensorSpec
    from learner.train import load_experiment
    from policies.checkpoint import checkpoint_bytes
    from policies.diffusion import DiffusionPolicy

    exp = load_experiment(read_toml(REPO / "configs" / "lift_smoke.toml"))
    keys = exp.policy.input_keys
    spec = PolicySpec(obs={k: TensorSpec(cp.OBS_SPEC[k][0], "float32") for k in keys}, action_dim=7)
    policy = DiffusionPolicy(exp.policy, spec)
    rng = np.random.default_rng(0)
    policy.normalizer.fit(
        {
            **{k: rng.normal(size=(64, *cp.OBS_SPEC[k][0])) for k in keys},
            "action": rng.uniform(-1, 1, size=(64, 7)),
        }
    )
    blob = checkpoint_bytes(policy, step=1, config={})
    print(f"fanout: checkpoint {len(blob) / 1e6:.1f} MB (configs/lift_smoke.toml)", flush=True)
    with tempfile.TemporaryDirectory() as root, _store(root) as endpoint:
        for i, k in enumerate(ks):
            first, last = cp.run(k, endpoint, blob, spec, f"v{i}")
            print(
                f"fanout K={k}: announcement -> first ready {first:.2f} s, all ready {last:.2f} s",
                flush=True,
            )


def _drain(buses: list, parts: list[list], spool_dir: Path) -> float:
    """Pre-fill one spool per client (not timed); time their Deliverers until all committed."""
    from bench.store_ingest import bench_deliverers

    return bench_deliverers(buses, parts, spool_dir, steps_per_chunk=50, max_in_flight=8)


def bench_ingest(ns: list[int], per_client: int) -> None:
    from bus.config import BusConfig
    from bus.session import Bus
    from episodes.store_client import wait_for_store
    from episodes.synthetic import synthetic_episode

    with (
        tempfile.TemporaryDirectory() as root,
        tempfile.TemporaryDirectory() as spools,
        _store(root) as endpoint,
    ):
        for j, n in enumerate(ns):
            buses = [
                Bus(BusConfig(connect=(endpoint,)), "actor", f"ingest-{j}-{i}") for i in range(n)
            ]
            wait_for_store(buses[-1], 20)  # every session reaches the store
            parts = [
                [synthetic_episode(f"ing-{j}-{i}-{e}", 200, seed=e) for e in range(per_client)]
                for i in range(n)
            ]
            mb = (
                sum(
                    ep.steps.actions.nbytes
                    + ep.steps.states.nbytes
                    + sum(a.nbytes for a in ep.steps.obs.values())
                    for part in parts
                    for ep in part
                )
                / 1e6
            )
            secs = _drain(buses, parts, Path(spools) / f"r{j}")
            for b in buses:
                b.close()
            total = n * per_client
            print(
                f"ingest N={n:2d} clients: {total} episodes in {secs:5.2f} s = "
                f"{total / secs:6.1f} episodes/s, {mb / secs:5.1f} MB/s",
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", nargs="+", default=["collect", "fanout", "ingest"])
    p.add_argument("--episodes", type=int, default=6, help="episodes per actor (collect)")
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--followers", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--per-client", type=int, default=8, help="episodes per ingest client")
    args = p.parse_args(argv)
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start")
    if "collect" in args.parts:
        bench_collect(args.episodes, args.actors)
    if "fanout" in args.parts:
        bench_fanout(args.followers)
    if "ingest" in args.parts:
        bench_ingest(args.clients, args.per_client)
    return 0


if __name__ == "__main__":
    sys.exit(main())
