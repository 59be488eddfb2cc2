"""What ``make run`` runs until the recipe conductor (``autoil run``, issue 8) exists.

The most complete pipeline that exists today, as local processes on one loopback Zenoh peer
network (multicast scouting off):

1. ``autoil store --root OUT/store --listen tcp/127.0.0.1:PORT``;
2. two ``autoil actor`` processes (cells ``cell-0`` and ``cell-1``, scripted Lift demonstrators)
   streaming episodes through their disk spools to the store;
3. ``autoil status`` while they run; then ``autoil episodes list`` and ``verify`` on the store,
   and ``autoil episodes replay --check`` on one episode of each cell.

    python -m autoil.embedded_default [--out runs/embedded-default] [--episodes 5]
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _autoil(*args: str) -> list[str]:
    return [sys.executable, "-m", "autoil.cli", *args]


def _say(text: str) -> None:
    print(f"[make run] {text}", flush=True)


def _start_store(root: Path, endpoint: str, log_dir: Path) -> subprocess.Popen:
    log = (log_dir / "store.log").open("w")
    proc = subprocess.Popen(_autoil("store", "--root", str(root), "--listen", endpoint),
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO)  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if "serving" in (log_dir / "store.log").read_text():
            return proc
        if proc.poll() is not None:
            raise SystemExit(f"the store exited at start: see {log_dir / 'store.log'}")
        time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"the store did not start within 60 s: see {log_dir / 'store.log'}")


def run(out: Path, episodes: int) -> int:
    out.mkdir(parents=True, exist_ok=True)
    root, logs = out / "store", out / "logs"
    logs.mkdir(exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    _say(f"store on {endpoint}, root {root}")
    store = _start_store(root, endpoint, logs)
    actors = []
    t0 = time.monotonic()
    try:
        for i in range(2):
            log = (logs / f"actor-{i}.log").open("w")
            actors.append(subprocess.Popen(_autoil(
                "actor", "--cell", f"cell-{i}", "--env", "Lift", "--episodes", str(episodes),
                "--seed", str(1000 * i), "--connect", endpoint, "--spool", str(out / f"spool-{i}"),
            ), stdout=log, stderr=subprocess.STDOUT, cwd=REPO))  # fmt: skip
        time.sleep(3)
        subprocess.run(_autoil("status", "--connect", endpoint), cwd=REPO)
        for i, proc in enumerate(actors):
            if proc.wait(timeout=900) != 0:
                _say(f"actor cell-{i} failed: see {logs / f'actor-{i}.log'}")
                return 1
        _say(f"2 actors x {episodes} Lift episodes collected and acknowledged in "
             f"{time.monotonic() - t0:.1f} s")  # fmt: skip
    finally:
        for proc in actors:
            if proc.poll() is None:
                proc.kill()
        store.terminate()
        store.wait(30)
    return _inspect(root)


def _inspect(root: Path) -> int:
    listing = subprocess.run(_autoil("episodes", "list", "--root", str(root), "--json"),
                             cwd=REPO, capture_output=True, text=True, check=True)  # fmt: skip
    rows = [json.loads(line) for line in listing.stdout.splitlines() if line.strip()]
    ok = sum(1 for r in rows if r["env_success"])
    _say(f"store holds {len(rows)} episodes, {ok} successful (simulator ground truth)")
    subprocess.run(_autoil("episodes", "list", "--root", str(root)), cwd=REPO)
    verify = subprocess.run(_autoil("episodes", "verify", "--root", str(root)), cwd=REPO)
    firsts = {r["cell"]: r["path"] for r in reversed(rows)}
    replay = subprocess.run(_autoil("episodes", "replay", "--check",
                                    *[str(root / p) for p in firsts.values()]), cwd=REPO)  # fmt: skip
    _say(f"done: episodes in {root / 'episodes'}, index {root / 'index.sqlite'}")
    return 0 if verify.returncode == 0 and replay.returncode == 0 and rows else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m autoil.embedded_default", description=__doc__)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "embedded-default")
    p.add_argument("--episodes", type=int, default=10, help="episodes per actor")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    return run(args.out, args.episodes)


if __name__ == "__main__":
    sys.exit(main())
