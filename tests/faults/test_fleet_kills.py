"""``kill -9`` of each service of a running fleet at random points, and a hung actor.

A router and, as its clients, a store, a success service, a reset service and two sim actors
(Lift, scripted, following reset plans). While they collect, each of store, success, reset and
one actor is SIGKILLed at a random moment (seeded; the seed is in the record) and started again
with the same arguments; the other actor is SIGSTOPped until ``autoil status`` calls it hung,
then continued. Afterwards: every episode an actor reported is in the store exactly once,
readable and tagged; every actor ended with "all delivered"; nothing was fixed by hand.
"""

from __future__ import annotations

import collections
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import REPO, free_port
from tests.faults.conftest import LONG
from tests.faults.fleet import log_text, spawn, wait_log, wait_until

EPISODE_RE = re.compile(r"(cell-\d): episode \d+ (\S+) success=")
ACKED_RE = re.compile(r"episode (\S+) committed by the store")
"""The delivery log line of an episode the store acknowledged as committed (actors.delivery)."""


def status(ep: str) -> dict[str, dict]:
    res = subprocess.run(
        [sys.executable, "-m", "autoil.cli", "status", "--json", "--connect", ep],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    try:
        return {m["id"]: m for m in json.loads(res.stdout or "[]")}
    except ValueError:
        return {}


def test_kill_9_each_service_and_a_hung_actor(tmp_path: Path, record) -> None:
    seed = int(os.environ.get("AUTOIL_FAULT_SEED", time.time_ns() % 10_000))
    rng = random.Random(seed)
    ep = f"tcp/127.0.0.1:{free_port()}"
    root, logs = tmp_path / "store", tmp_path / "logs"
    logs.mkdir()
    toml = tmp_path / "fleet.toml"
    toml.write_text(
        "[actor]\nquality = 0.9\n[reset]\ntimeout_s = 60.0\n"
    )  # wall clock: loaded 2 cores
    client = ("--mode", "client", "--connect", ep, "--set", "bus.heartbeat_interval_s=0.5")
    n_eps = 10 if LONG else 2  # cell-1: stopped after its first, collects its second meanwhile
    # cell-0's first run collects until it is killed (--episodes 0: it cannot finish before its
    # kill point, whatever the machine's speed); after the restart, n_after
    first_eps, n_after = 0, (10 if LONG else 1)
    args = {
        "router": ("router", "--listen", ep),
        "store": ("store", "--root", str(root), *client),
        "success": ("success", *client),
        "reset": (
            "reset",
            "--config",
            str(toml),
            "--cell",
            "cell-0",
            "--cell",
            "cell-1",
            "--accounting",
            str(tmp_path / "reset_accounting.json"),
            *client,
        ),
        **{
            f"cell-{i}": (
                "actor",
                "--cell",
                f"cell-{i}",
                "--env",
                "Lift",
                "--follow-resets",
                "--episodes",
                str(first_eps if i == 0 else n_eps),
                "--seed",
                str(100 * i),
                "--config",
                str(toml),
                "--spool",
                str(tmp_path / f"spool-{i}"),
                *client,
            )
            for i in range(2)
        },
    }
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str) -> None:
        procs[name] = spawn(logs / f"{name}.log", *args[name])

    def restart(name: str) -> None:
        """cell-0 starts with more episodes than it collects before its kill point; once
        restarted, n_after more (one is enough) show it delivers its spool and goes on."""
        if name == "cell-0":
            argv = list(args[name])
            argv[argv.index("--episodes") + 1] = str(n_after)
            args[name] = tuple(argv)
        start(name)

    killed: list[str] = []
    try:
        start("router")
        wait_log(logs / "router.log", "listening", 30)
        for name in ("store", "success", "reset", "cell-0", "cell-1"):
            start(name)
        wait_log(logs / "cell-1.log", "episode 1 ", 240)
        # a hung actor: stopped until status flags it, then continued
        assert procs["cell-1"].poll() is None
        os.kill(procs["cell-1"].pid, signal.SIGSTOP)
        t_stop, seen = time.monotonic(), {}

        def hung() -> bool:
            seen.update(status(ep))
            return seen.get("cell-1", {}).get("hung") is True

        wait_until(hung, 60, f"cell-1 hung (status: {seen})")
        hung_after_s = time.monotonic() - t_stop
        os.kill(procs["cell-1"].pid, signal.SIGCONT)
        victims = ["store", "success", "reset"] * (3 if LONG else 1)
        rng.shuffle(victims)
        victims.insert(rng.randrange(len(victims) + 1), "cell-0")
        for name in victims:
            time.sleep(rng.uniform(0.5, 6.0 if LONG else 3.0))  # while the fleet collects
            if procs[name].poll() is not None:
                continue  # an actor that already finished
            if name == "cell-0":  # the state its kill needs: collecting, past one more episode
                wait_log(
                    logs / "cell-0.log",
                    "cell-0: episode ",
                    240,
                    after=len(log_text(logs / "cell-0.log")),
                )
            procs[name].kill()
            procs[name].wait(10)
            killed.append(name)
            time.sleep(rng.uniform(0.0, 2.0 if LONG else 1.0))
            restart(name)
        assert "cell-0" in killed, "the actor finished before its kill point"
        for cell in ("cell-0", "cell-1"):
            rc = procs[cell].wait(timeout=600 if LONG else 400)
            assert rc == 0, f"{cell} exited {rc}:\n{log_text(logs / f'{cell}.log')[-3000:]}"
            assert "all delivered" in log_text(logs / f"{cell}.log")[-2000:]
        reported = {
            eid
            for cell in ("cell-0", "cell-1")
            for _c, eid in EPISODE_RE.findall(log_text(logs / f"{cell}.log"))
        }

        def listing() -> list[dict]:
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "autoil.cli",
                    "episodes",
                    "list",
                    "--root",
                    str(root),
                    "--json",
                ],
                cwd=REPO,
                capture_output=True,
                text=True,
            )
            return [json.loads(x) for x in out.stdout.splitlines() if x.strip()]

        wait_until(
            lambda: {e["episode_id"] for e in listing() if e.get("latest_tag")} >= reported,
            90,
            "every reported episode tagged",
        )
        rows = listing()
        counts = collections.Counter(e["episode_id"] for e in rows)
        assert reported <= set(counts), f"missing {reported - set(counts)}"
        assert max(counts.values()) == 1
        verify = subprocess.run(
            [sys.executable, "-m", "autoil.cli", "episodes", "verify", "--root", str(root)],
            cwd=REPO,
            capture_output=True,
            text=True,
        )
        assert verify.returncode == 0, verify.stdout[-2000:] + verify.stderr[-2000:]
        assert not list(root.rglob("*.partial"))
        for name in ("store", "success", "reset", "router"):
            assert procs[name].poll() is None, (
                f"{name} is down:\n{log_text(logs / f'{name}.log')[-2000:]}"
            )
        # acked: what the actors' logs say the store committed; present: found once in the store
        acked = {
            eid
            for cell in ("cell-0", "cell-1")
            for eid in ACKED_RE.findall(log_text(logs / f"{cell}.log"))
        }
        present = sum(counts.get(eid) == 1 for eid in acked)
    except BaseException:  # the failure report shows each process's last lines (the tmp dir goes)
        for f in sorted(logs.glob("*.log")):
            print(f"==== {f.name} (seed {seed}; killed {killed}):\n{log_text(f)[-2500:]}")
        raise
    finally:
        for p in procs.values():
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
                p.kill()
                p.wait(10)
    record(
        "crash",
        "kill -9 of each service of a running fleet; a hung actor",
        f"router + store, success, reset and 2 Lift actors (follow resets) as client processes; "
        f"SIGKILL at random points (seed {seed}) of {', '.join(killed)}, each restarted with the "
        "same arguments (cell-0 asked for fewer episodes the second time); before that, "
        "cell-1 SIGSTOPped mid-collection",
        f"every killed service, restarted by the test, served again and the fleet went on; the "
        f"hung actor was reported hung by autoil status after {hung_after_s:.1f} s and resumed "
        f"on SIGCONT; both actors ended 'all delivered'; all {len(reported)} reported episodes "
        "stored once, readable (episodes verify) and tagged",
        acked=len(acked),
        present=present,
    )
