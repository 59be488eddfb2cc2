"""Store ingest and read throughput: via the bus vs raw MCAP writes of the same episodes.

    PYTHONPATH=. python bench/store_ingest.py [--episodes 20] [--steps 200] [--images 2]
                                              [--repeats 3] [--dir D]

Measures, on the same disk (``--dir``, default a temp dir under /tmp), each repeat running every
mode once in turn (interleaved, so that a noisy neighbour hits all modes alike), medians reported:

1. raw: ``episodes.format.write_episode`` of each episode (zstd, fsync, rename) — the ceiling;
2. bus, sequential client: ``episodes.store_client.send_chunk`` one chunk at a time to an
   ``autoil store`` subprocess over Zenoh on loopback — also commit latency (final chunk sent ->
   ``committed`` ack: finish the MCAP file + fsync + rename + index);
3. bus, actor path: ``actors.delivery.Deliverer`` draining a pre-filled ``Spool`` (pipelined
   chunk queries, spooled bytes sent as they are), 1 client, and 2 clients (two sessions and
   spools, half the episodes each) — timed from start until every episode is committed;
4. read: ``read_episode`` of every stored file (page cache warm), and ``fetch_episode`` over the
   bus (chunked BlobRead + sha256 + parse), once.

MB = 10^6 bytes of raw step arrays unless it says "file MB". Images are smooth moving patterns
(noise-free like rendered sim frames: compressible, unlike random bytes). Every mode writes new
episode ids, so the store never answers from its index.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from actors.delivery import Deliverer
from actors.spool import Spool
from bus.config import BusConfig, free_port
from bus.session import Bus
from episodes import store_client as sc
from episodes.chunks import split_episode
from episodes.format import Episode, read_episode, write_episode
from episodes.store_client import wait_for_store
from episodes.synthetic import synthetic_episode

REPO = Path(__file__).resolve().parents[1]


def camera_like(n: int, hw: int, seed: int) -> np.ndarray:
    """(n, hw, hw, 3) uint8 frames: a smooth rendered-looking scene drifting one pixel per step."""
    y, x = np.mgrid[0:hw, 0 : hw * 2]
    scene = np.stack(
        [128 + 100 * np.sin(x / 9.0 + c + seed) * np.cos(y / 13.0) for c in range(3)], -1
    )
    return np.stack([np.roll(scene, i, axis=1)[:, :hw] for i in range(n)]).astype(np.uint8)


def make_episodes(args: argparse.Namespace) -> list[Episode]:
    out = []
    for i in range(args.episodes):
        ep = synthetic_episode(f"bench-{i:04d}", args.steps, seed=i)
        obs = dict(ep.steps.obs)
        for c in range(args.images):
            obs[f"cam{c}_image"] = camera_like(args.steps, args.image_hw, i * 10 + c)
        out.append(replace(ep, steps=replace(ep.steps, obs=obs)))
    return out


def raw_bytes(ep: Episode) -> int:
    s = ep.steps
    return sum(
        a.nbytes for a in (s.t_ns, s.actions, s.states, s.rewards, *s.obs.values()) if a is not None
    )


def renamed(episodes: list[Episode], tag: str) -> list[Episode]:
    """The same episodes under new ids (``<id>-<tag>``)."""
    return [
        replace(ep, meta=replace(ep.meta, episode_id=f"{ep.meta.episode_id}-{tag}"))
        for ep in episodes
    ]


def bench_raw(episodes: list[Episode], out: Path) -> float:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for ep in episodes:
        write_episode(out / f"{ep.meta.episode_id}.mcap", ep)
    return time.perf_counter() - t0


def bench_bus(bus: Bus, episodes: list[Episode], steps_per_chunk: int) -> tuple[float, list[float]]:
    latencies = []
    t0 = time.perf_counter()
    for ep in episodes:
        chunks = sc.episode_chunks(ep, steps_per_chunk)
        for chunk in chunks[:-1]:
            assert sc.send_chunk(bus, chunk, 30, cell=ep.meta.cell).status == "stored"
        t_final = time.perf_counter()
        assert sc.send_chunk(bus, chunks[-1], 30).status == "committed"
        latencies.append(time.perf_counter() - t_final)
    return time.perf_counter() - t0, latencies


def bench_deliverers(
    buses: list[Bus],
    parts: list[list[Episode]],
    spool_dir: Path,
    steps_per_chunk: int,
    max_in_flight: int,
) -> float:
    """Pre-fill one spool per client (not timed), then time their deliverers draining them."""
    spools, deliverers = [], []
    for i, (bus, part) in enumerate(zip(buses, parts)):
        spool = Spool(spool_dir / f"client{i}")
        for ep in part:
            spool.append_episode(
                split_episode(ep.meta, ep.steps, ep.initial_state, steps_per_chunk)
            )
        spools.append(spool)
        deliverers.append(Deliverer(bus, spool, timeout_s=30, max_in_flight=max_in_flight))
    t0 = time.perf_counter()
    for d in deliverers:
        d.start()
    for d in deliverers:
        assert d.wait_idle(600), "delivery did not finish"
    elapsed = time.perf_counter() - t0
    for d, spool in zip(deliverers, spools):
        d.stop()
        assert not spool.pending(), "episodes left in the spool"
        spool.close()
    shutil.rmtree(spool_dir)
    return elapsed


def report(what: str, seconds: float, n: int, mb: float, file_mb: float | None = None) -> None:
    extra = f", {file_mb / seconds:6.1f} file MB/s" if file_mb is not None else ""
    rates = f"{n / seconds:6.1f} episodes/s  {mb / seconds:6.1f} MB/s{extra}"
    print(f"{what:<46} {seconds:7.3f} s  {rates}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--images", type=int, default=2, help="cameras per step")
    p.add_argument("--image-hw", type=int, default=84)
    p.add_argument("--steps-per-chunk", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats of every mode")
    p.add_argument("--in-flight", type=int, default=4, help="Deliverer.max_in_flight")
    p.add_argument("--dir", type=Path, help="work directory (its disk is measured); default /tmp")
    p.add_argument("--ingest-workers", type=int, help="store.ingest_workers (default: the store's)")
    args = p.parse_args(argv)
    base = Path(tempfile.mkdtemp(prefix="store-bench-", dir=args.dir))
    episodes = make_episodes(args)
    mb = sum(map(raw_bytes, episodes)) / 1e6
    n, hw = len(episodes), args.image_hw
    print(
        f"{n} episodes x {args.steps} steps, {args.images} camera(s) {hw}x{hw}, {mb:.1f} MB raw;"
        f" chunks of {args.steps_per_chunk} steps; {args.repeats} interleaved repeats; "
        f"dir {base}; load average {os.getloadavg()[0]:.2f}"
    )
    port, fleet = free_port(), "bench"
    cmd = [
        sys.executable,
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(base / "store"),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--fleet",
        fleet,
    ]
    if args.ingest_workers is not None:
        cmd += ["--set", f"store.ingest_workers={args.ingest_workers}"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    times: dict[str, list[float]] = {m: [] for m in ("raw", "seq", "deliver1", "deliver2")}
    latencies: list[float] = []
    try:
        cfg = BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet, query_timeout_s=30)
        with Bus(cfg, "bench", "store-bench") as bus, Bus(cfg, "bench", "store-bench-2") as bus2:
            wait_for_store(bus, 30)
            sc.send_episode(bus, synthetic_episode("warmup", 10))
            for r in range(args.repeats):
                times["raw"].append(bench_raw(renamed(episodes, f"raw{r}"), base / "raw"))
                t, lat = bench_bus(bus, renamed(episodes, f"seq{r}"), args.steps_per_chunk)
                times["seq"].append(t)
                latencies += lat
                times["deliver1"].append(
                    bench_deliverers(
                        [bus],
                        [renamed(episodes, f"d1r{r}")],
                        base / "spool",
                        args.steps_per_chunk,
                        args.in_flight,
                    )
                )
                eps2 = renamed(episodes, f"d2r{r}")
                times["deliver2"].append(
                    bench_deliverers(
                        [bus, bus2],
                        [eps2[::2], eps2[1::2]],
                        base / "spool",
                        args.steps_per_chunk,
                        args.in_flight,
                    )
                )
            t0 = time.perf_counter()
            for ep in renamed(episodes, "seq0"):
                sc.fetch_episode(bus, ep.meta.episode_id)
            t_fetch = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(10)
    file_mb = sum(f.stat().st_size for f in (base / "raw").glob("*-raw0.mcap")) / 1e6
    files = sorted((base / "store" / "episodes").rglob("bench-*-seq0.mcap"))
    t0 = time.perf_counter()
    for f in files:
        read_episode(f)
    t_read = time.perf_counter() - t0
    med = {m: float(np.median(v)) for m, v in times.items()}
    print(f"compressed files: {file_mb:.1f} MB ({mb / file_mb:.1f}x); medians of {args.repeats}:")
    report("raw write_episode (zstd+fsync+rename)", med["raw"], n, mb, file_mb)
    labels = {
        "seq": "bus, sequential send_chunk (1 client)",
        "deliver1": f"bus, Deliverer in-flight {args.in_flight} (1 client)",
        "deliver2": f"bus, Deliverer in-flight {args.in_flight} (2 clients)",
    }
    for m, label in labels.items():
        report(label, med[m], n, mb, file_mb)
        paired = np.median([tr / tm for tr, tm in zip(times["raw"], times[m])])
        print(
            f"  / raw write throughput: {med['raw'] / med[m]:.2f} (median of paired repeats "
            f"{paired:.2f}; per repeat {', '.join(f'{t:.3f}' for t in times[m])} s)"
        )
    print(f"  raw per repeat: {', '.join(f'{t:.3f}' for t in times['raw'])} s")
    ms = np.array(latencies) * 1e3
    p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
    print(
        f"commit latency (sequential client, {len(ms)} episodes): p50 {p50:.1f} ms  "
        f"p99 {p99:.1f} ms  max {ms.max():.1f} ms"
    )
    report("read_episode from disk (page cache warm)", t_read, n, mb, file_mb)
    report("fetch_episode via bus (BlobRead+sha+parse)", t_fetch, n, mb, file_mb)
    shutil.rmtree(base)
    return 0


if __name__ == "__main__":
    sys.exit(main())
