"""What ``make run`` runs until the recipe conductor (``autoil run``, issue 8) exists.

The most complete loop that exists today — round 0 of the recipe — as local processes on one
loopback Zenoh peer network (multicast scouting off), every step over the bus:

1. ``autoil store``; two ``autoil actor`` processes (cells ``cell-0``, ``cell-1``) with scripted
   Lift demonstrators collect the human demonstrations into it through their disk spools;
2. ``autoil learner`` (``configs/lift_smoke.toml``) gets a train request, fetches the episodes
   from the store, trains Diffusion Policy, uploads and announces the checkpoint;
3. the same two cells, now ``--policy learned``, pick the announced checkpoint up (hot swap),
   collect autonomous rollouts, and their success rate (simulator ground truth) is reported with
   a 95% Wilson interval; the store is verified and one episode per cell replayed exactly.

    python -m autoil.embedded_default [--out runs/embedded-default] [--demos 10] [--rollouts 5]
                                      [--train-steps 600]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "lift_smoke.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _autoil(*args: str) -> list[str]:
    return [sys.executable, "-m", "autoil.cli", *args]


def _say(text: str) -> None:
    print(f"[make run] {text}", flush=True)


class Fleet:
    """The processes of the run; all are stopped at the end."""

    def __init__(self, out: Path):
        self.out, self.logs = out, out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *args: str, wait_for: str | None = None) -> subprocess.Popen:
        log_path = self.logs / f"{name}.log"
        proc = subprocess.Popen(_autoil(*args), stdout=log_path.open("w"), stderr=subprocess.STDOUT,
                                cwd=REPO)  # fmt: skip
        self.procs.append(proc)
        deadline = time.monotonic() + 120
        while wait_for and wait_for not in log_path.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"{name} did not start: see {log_path}")
            time.sleep(0.2)
        return proc

    def actors(self, policy: str, episodes: int, seed0: int) -> None:
        """Run both cells to completion with ``policy``; raises SystemExit when one fails."""
        procs = [self.start(f"actor-{i}-{policy}", "actor", "--cell", f"cell-{i}", "--env", "Lift",
                            "--policy", policy, "--checkpoint-policy", "dp-lift-smoke",
                            "--episodes", str(episodes), "--seed", str(seed0 + 1000 * i),
                            "--connect", self.endpoint, "--spool", str(self.out / f"spool-{i}"))
                 for i in range(2)]  # fmt: skip
        for i, proc in enumerate(procs):
            if proc.wait(timeout=1800) != 0:
                raise SystemExit(f"actor cell-{i} failed: see {self.logs}/actor-{i}-{policy}.log")

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


def train(fleet: Fleet, steps: int) -> str:
    """Ask the learner for round 0 and wait for its result; returns the checkpoint version."""
    from bus.config import BusConfig
    from bus.messages import TrainRequest, TrainResult
    from bus.session import Bus

    with Bus(BusConfig(connect=(fleet.endpoint,)), "conductor", f"make-run-{os.getpid()}") as bus:
        deadline = time.monotonic() + 60
        while not any(r == "learner" for r, _ in bus.alive()) and time.monotonic() < deadline:
            time.sleep(0.2)
        results: list[TrainResult] = []
        bus.subscribe(bus.keys.train_result("round-0"), TrainResult, lambda _k, r: results.append(r))
        req = TrainRequest(request_id="round-0", policy="dp-lift-smoke", round=0, steps=steps)
        ack = bus.query(bus.keys.train_request(), req, TrainResult, timeout_s=30)
        if not ack.ok:
            raise SystemExit(f"the learner refused: {ack.reason}")
        t0 = time.monotonic()
        while not results:
            time.sleep(2)
            if int(time.monotonic() - t0) % 30 < 2:
                _say(f"training ({time.monotonic() - t0:.0f} s; progress in {fleet.logs}/learner.log)")
    if not results[0].ok:
        raise SystemExit(f"training failed: {results[0].reason}")
    return results[0].version


def report(root: Path, version: str) -> int:
    from autoil.eval_cmd import wilson_interval

    listing = subprocess.run(_autoil("episodes", "list", "--root", str(root), "--json"),
                             cwd=REPO, capture_output=True, text=True, check=True)  # fmt: skip
    rows = [json.loads(line) for line in listing.stdout.splitlines() if line.strip()]
    human = [r for r in rows if r["source"] == "human"]
    auto = [r for r in rows if r["source"] == "autonomous" and r["policy_version"] == version]
    ok = sum(1 for r in auto if r["env_success"])
    lo, hi = wilson_interval(ok, len(auto))
    _say(f"human demonstrations: {len(human)} ({sum(1 for r in human if r['env_success'])} successful)")
    _say(f"autonomous rollouts of {version}: {ok}/{len(auto)} successful "
         f"(rate {ok / max(1, len(auto)):.2f}, 95% CI [{lo:.2f}, {hi:.2f}]; few trials: see "
         f"`autoil eval` for a proper evaluation)")  # fmt: skip
    verify = subprocess.run(_autoil("episodes", "verify", "--root", str(root)), cwd=REPO)
    firsts = {r["cell"]: r["path"] for r in reversed(human)}
    replay = subprocess.run(_autoil("episodes", "replay", "--check",
                                    *[str(root / p) for p in firsts.values()]), cwd=REPO)  # fmt: skip
    _say(f"done: store {root} (index.sqlite, episodes/, checkpoints/)")
    return 0 if verify.returncode == 0 and replay.returncode == 0 and auto else 1


def run(out: Path, demos: int, rollouts: int, train_steps: int) -> int:
    fleet = Fleet(out)
    root = out / "store"
    _say(f"store on {fleet.endpoint}, root {root}; logs in {fleet.logs}")
    t0 = time.monotonic()
    try:
        fleet.start("store", "store", "--root", str(root), "--listen", fleet.endpoint,
                    wait_for="serving")  # fmt: skip
        fleet.start("learner", "learner", "--config", str(CONFIG), "--work-dir",
                    str(out / "learner"), "--connect", fleet.endpoint, wait_for="serving")  # fmt: skip
        fleet.actors("scripted", demos, seed0=0)
        _say(f"collected 2 x {demos} scripted demonstrations ({time.monotonic() - t0:.0f} s)")
        version = train(fleet, train_steps)
        _say(f"trained and announced {version} ({time.monotonic() - t0:.0f} s)")
        fleet.actors("learned", rollouts, seed0=500)
        _say(f"collected 2 x {rollouts} autonomous rollouts with {version} "
             f"({time.monotonic() - t0:.0f} s)")  # fmt: skip
    finally:
        fleet.stop()
    return report(root, version)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m autoil.embedded_default",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--out", type=Path, default=REPO / "runs" / "embedded-default")
    p.add_argument("--demos", type=int, default=10, help="scripted demonstrations per cell")
    p.add_argument("--rollouts", type=int, default=5, help="autonomous rollouts per cell")
    p.add_argument("--train-steps", type=int, default=600, help="gradient steps of round 0")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    return run(args.out, args.demos, args.rollouts, args.train_steps)


if __name__ == "__main__":
    sys.exit(main())
