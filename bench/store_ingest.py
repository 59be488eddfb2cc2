"""Store ingest and read throughput: via the bus vs raw MCAP writes of the same episodes.

    PYTHONPATH=. python bench/store_ingest.py [--episodes 20] [--steps 200] [--images 2] [--dir D]

Measures, on the same disk (``--dir``, default a temp dir under /tmp):

1. raw: ``episodes.format.write_episode`` of each episode (zstd, fsync, rename) — the ceiling;
2. bus: the same episodes sent as chunks (``--steps-per-chunk``) to an ``autoil store``
   subprocess over Zenoh on loopback, one client, one episode at a time — throughput and commit
   latency (final chunk sent -> ``committed`` ack: concat + MCAP encode + fsync + rename + index);
3. read: ``read_episode`` of every stored file (page cache warm), and ``fetch_episode`` over the
   bus (chunked BlobRead + sha256 + parse).

MB = 10^6 bytes of raw step arrays unless it says "file MB". Images are smooth moving patterns
(noise-free like rendered sim frames: compressible, unlike random bytes).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bus.config import BusConfig
from bus.errors import BusTimeout
from bus.messages import EpisodeList, EpisodeQuery
from bus.session import Bus
from episodes.format import Episode, read_episode, write_episode
from episodes.synthetic import synthetic_episode
from replay_store import client as sc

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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(bus: Bus, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            bus.query(bus.keys.store_episodes("list"), EpisodeQuery(limit=1), EpisodeList, 0.5)
            return
        except BusTimeout:
            if time.monotonic() > deadline:
                raise


def bench_raw(episodes: list[Episode], out: Path) -> float:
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
            assert sc.send_chunk(bus, chunk, 30).status == "stored"
        t_final = time.perf_counter()
        assert sc.send_chunk(bus, chunks[-1], 30).status == "committed"
        latencies.append(time.perf_counter() - t_final)
    return time.perf_counter() - t0, latencies


def report(what: str, seconds: float, n: int, mb: float, file_mb: float | None = None) -> None:
    extra = f", {file_mb / seconds:7.1f} file MB/s" if file_mb is not None else ""
    rates = f"{n / seconds:7.1f} episodes/s  {mb / seconds:7.1f} MB/s{extra}"
    print(f"{what:<44} {seconds:7.3f} s  {rates}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--images", type=int, default=2, help="cameras per step")
    p.add_argument("--image-hw", type=int, default=84)
    p.add_argument("--steps-per-chunk", type=int, default=50)
    p.add_argument("--dir", type=Path, help="work directory (its disk is measured); default /tmp")
    args = p.parse_args(argv)
    base = Path(tempfile.mkdtemp(prefix="store-bench-", dir=args.dir))
    episodes = make_episodes(args)
    mb = sum(map(raw_bytes, episodes)) / 1e6
    n = len(episodes)
    hw = args.image_hw
    print(f"{n} episodes x {args.steps} steps, {args.images} camera(s) {hw}x{hw}, {mb:.1f} MB raw;"
          f" chunks of {args.steps_per_chunk} steps; dir {base}")  # fmt: skip
    (base / "raw").mkdir()
    t_raw = bench_raw(episodes, base / "raw")
    file_mb = sum(f.stat().st_size for f in (base / "raw").glob("*.mcap")) / 1e6
    port, fleet = free_port(), "bench"
    cmd = [sys.executable, "-m", "autoil.cli", "store", "--root", str(base / "store"),
           "--listen", f"tcp/127.0.0.1:{port}", "--fleet", fleet]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        cfg = BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet, query_timeout_s=30)
        with Bus(cfg, "bench", "store-bench") as bus:
            wait_ready(bus)
            sc.send_episode(bus, synthetic_episode("warmup", 10))
            t_bus, lat = bench_bus(bus, episodes, args.steps_per_chunk)
            t0 = time.perf_counter()
            for ep in episodes:
                sc.fetch_episode(bus, ep.meta.episode_id)
            t_fetch = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(10)
    files = sorted((base / "store" / "episodes").rglob("bench-*.mcap"))
    t0 = time.perf_counter()
    for f in files:
        read_episode(f)
    t_read = time.perf_counter() - t0
    print(f"compressed files: {file_mb:.1f} MB ({mb / file_mb:.1f}x)")
    report("raw write_episode (zstd+fsync+rename)", t_raw, n, mb, file_mb)
    report("ingest via bus -> autoil store (1 client)", t_bus, n, mb, file_mb)
    print(f"  bus ingest / raw write throughput: {t_raw / t_bus:.2f}")
    ms = np.array(lat) * 1e3
    p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
    print(f"  commit latency: p50 {p50:.1f} ms  p99 {p99:.1f} ms  max {ms.max():.1f} ms")
    report("read_episode from disk (page cache warm)", t_read, n, mb, file_mb)
    report("fetch_episode via bus (BlobRead+sha+parse)", t_fetch, n, mb, file_mb)
    shutil.rmtree(base)
    return 0


if __name__ == "__main__":
    sys.exit(main())
