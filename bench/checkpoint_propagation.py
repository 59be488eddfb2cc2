"""Checkpoint propagation: announcement -> K actors fetched, verified, loaded and ready to swap.

A reference-size low-dim Diffusion Policy (``configs/lift.toml``: down_dims [256,512,1024],
embedding 256, To=2; ~66M U-Net parameters, ~265 MB of float32 with the EMA copy's tensors) is
uploaded to a real ``autoil store`` (subprocess, loopback), then announced. K follower processes
(each a Bus + ``actors.checkpoints.CheckpointFollower`` with the real loader) report the wall time
at which the checkpoint was ready in them. Measured: announcement -> first and last ready, for
K = 1, 2, 4. All on one machine: the wall clock is shared by the processes.

Run: ``.venv/bin/python bench/checkpoint_propagation.py [--actors 1 2 4]``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bus.config import free_port  # noqa: E402

OBS_SPEC = {
    "object": ((10,), "float32"),
    "robot0_eef_pos": ((3,), "float32"),
    "robot0_eef_quat": ((4,), "float32"),
    "robot0_gripper_qpos": ((2,), "float32"),
}


def make_blob() -> tuple[bytes, object]:
    import numpy as np

    from bus.config import read_toml
    from bus.messages import PolicySpec, TensorSpec
    from learner.train import load_experiment
    from policies.checkpoint import checkpoint_bytes
    from policies.diffusion import DiffusionPolicy

    exp = load_experiment(read_toml(REPO / "configs" / "lift.toml"))
    keys = exp.policy.input_keys
    spec = PolicySpec(obs={k: TensorSpec(OBS_SPEC[k][0], "float32") for k in keys}, action_dim=7)
    policy = DiffusionPolicy(exp.policy, spec)
    rng = np.random.default_rng(0)
    policy.normalizer.fit(
        {
            **{k: rng.normal(size=(64, *OBS_SPEC[k][0])) for k in keys},
            "action": rng.uniform(-1, 1, size=(64, 7)),
        }
    )
    return checkpoint_bytes(policy, step=1, config={}), spec


def follower(endpoint: str, policy: str, ready_q: mp.Queue, go: mp.Event) -> None:
    from actors.checkpoints import CheckpointFollower
    from bus.config import BusConfig
    from bus.session import Bus

    with Bus(BusConfig(connect=(endpoint,)), "actor", f"bench-{mp.current_process().pid}") as bus:
        f = CheckpointFollower(bus, policy, OBS_SPEC, 7, fetch_timeout_s=120)
        f.start()
        ready_q.put(("started", 0))
        while f.latest() is None:
            time.sleep(0.002)
        ready_q.put(("ready", time.time()))
        go.wait(60)
        f.stop()


def run(k: int, endpoint: str, blob: bytes, spec: object, version: str) -> tuple[float, float]:
    import hashlib

    from bus.blobs import put_blob
    from bus.config import BusConfig
    from bus.messages import CheckpointAnnouncement
    from bus.session import Bus

    ctx = mp.get_context("spawn")
    q, go = ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=follower, args=(endpoint, "dp-lift", q, go)) for _ in range(k)]
    for p in procs:
        p.start()
    for _ in range(k):
        assert q.get(timeout=120)[0] == "started"
    with Bus(BusConfig(connect=(endpoint,)), "learner", "bench") as bus:
        put_blob(bus, bus.keys.store_checkpoints("put"), f"dp-lift.{version}", blob, "{}")
        time.sleep(1.0)  # followers' subscriptions are in place
        sha = hashlib.sha256(blob).hexdigest()
        t0 = time.time()
        bus.put(
            bus.keys.checkpoint("dp-lift"),
            CheckpointAnnouncement(
                policy="dp-lift",
                version=version,
                sha256=sha,
                size_bytes=len(blob),
                spec=spec,
                t_unix_ns=time.time_ns(),
            ),
        )
        times = sorted(q.get(timeout=300)[1] - t0 for _ in range(k))
    go.set()
    for p in procs:
        p.join(30)
    return times[0], times[-1]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4])
    args = p.parse_args()
    blob, spec = make_blob()
    print(f"checkpoint: {len(blob) / 1e6:.1f} MB (configs/lift.toml, reference-size low-dim DP)")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as root:
        store = subprocess.Popen(
            [sys.executable, "-m", "autoil.cli", "store", "--root", root, "--listen", endpoint],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            while "serving" not in (store.stdout.readline() or "serving"):
                pass
            for i, k in enumerate(args.actors):
                first, last = run(k, endpoint, blob, spec, f"v{i}")
                print(
                    f"{k} actor(s): announcement -> first ready {first:.2f} s, "
                    f"all ready {last:.2f} s"
                )
        finally:
            store.terminate()
            store.wait(30)


if __name__ == "__main__":
    main()
