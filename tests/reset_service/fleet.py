"""A real reset fleet on loopback: store, reset service, sim actors following resets, and an
observer that tags committed episodes (from the env's ground truth), resolves operator requests
and records every plan, result and status it sees. Used by the end-to-end test and
``bench/reset_turnaround.py``."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus import messages as m
from bus.config import BusConfig
from bus.session import Bus
from tests.conftest import Procs, free_port, wait_for

FLEET_TOML = """
[actor]
quality = 0.0

[reset]
explicit_from_failures = true
explicit_fraction = 0.4
timeout_s = 60.0  # a wall-clock bound: pick-and-place takes >15 s on a loaded 2-core machine
metrics_interval_s = 0.5
"""


@dataclass
class Observed:
    plans: list[tuple[float, m.ResetPlan]] = field(default_factory=list)
    results: list[tuple[float, m.ResetResult]] = field(default_factory=list)
    statuses: list[tuple[float, m.CellStatus]] = field(default_factory=list)
    tags: dict[str, m.Tag] = field(default_factory=dict)
    requests: list[m.OperatorRequest] = field(default_factory=list)
    resolved: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


class Observer:
    """In-process bus client: the success detector and the operator of the test fleet."""

    def __init__(self, endpoint: str, operator_s: float = 0.2):
        self.bus = Bus(BusConfig(connect=(endpoint,)), "observer", "observer-0")
        self.seen, self.operator_s = Observed(), operator_s
        k, b = self.bus.keys, self.bus
        b.subscribe(k.reset_plans_all(), m.ResetPlan, lambda _k, p: self._add(self.seen.plans, p))
        b.subscribe(
            k.reset_results_all(), m.ResetResult, lambda _k, r: self._add(self.seen.results, r)
        )
        b.subscribe(
            k.cell_status_all(), m.CellStatus, lambda _k, s: self._add(self.seen.statuses, s)
        )
        b.subscribe(k.committed_all(), m.EpisodeCommitted, self._tag)
        b.subscribe(k.operator_requests_all(), m.OperatorRequest, self._operator)

    def _add(self, where: list, msg: object) -> None:
        with self.seen.lock:
            where.append((time.time_ns(), msg))

    def _tag(self, _key: str, c: m.EpisodeCommitted) -> None:
        ok = bool(c.meta.env_success)
        tag = m.Tag(
            episode_id=c.meta.episode_id,
            label="success" if ok else "failure",
            score=1.0 if ok else 0.0,
            detector="env",
            cell=c.meta.cell,
            t_unix_ns=time.time_ns(),
        )
        with self.seen.lock:
            self.seen.tags[tag.episode_id] = tag
        self.bus.put(self.bus.keys.tag(tag.episode_id), tag)

    def _operator(self, _key: str, req: m.OperatorRequest) -> None:
        with self.seen.lock:
            self.seen.requests.append(req)
        threading.Timer(self.operator_s, self._resolve, (req.request_id,)).start()

    def _resolve(self, request_id: str) -> None:
        self.bus.put(
            self.bus.keys.operator_resolution(request_id),
            m.OperatorResolution(
                request_id=request_id,
                operator="tester",
                seconds=self.operator_s,
                t_unix_ns=time.time_ns(),
            ),
        )
        with self.seen.lock:
            self.seen.resolved.append(request_id)

    def close(self) -> None:
        self.bus.close()


def _accounted(path: Path, episodes: int, observer: Observer) -> bool:
    try:
        total = json.loads(path.read_text())["total"]
    except (OSError, ValueError, KeyError):
        return False
    with observer.seen.lock:
        n_results = len(observer.seen.results)
    return total["episodes"] >= episodes and total["resets"] + total["failures"] >= n_results


def run_fleet(
    procs: Procs,
    tmp: Path,
    *,
    episodes_per_cell: int,
    fail_prob: float,
    seeds: tuple[int, ...] = (0, 11),
    extra_set: tuple[str, ...] = (),
    timeout_s: float = 300.0,
    horizon: int = 0,
) -> tuple[Observed, dict, Path]:
    """Run the fleet until every actor is done; returns (observed, accounting JSON, store root).
    ``horizon``: the actors' episode length in steps (0: the task's default)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    root, acct = tmp / "store", tmp / "reset_accounting.json"
    toml = tmp / "fleet.toml"
    toml.write_text(
        FLEET_TOML.replace("quality = 0.0\n", f"quality = 0.0\nhorizon = {horizon}\n")
        if horizon
        else FLEET_TOML
    )
    procs.store(str(root), ep)
    sets = [a for s in extra_set for a in ("--set", s)]
    service = procs.start(
        "-m",
        "autoil.cli",
        "reset",
        "--connect",
        ep,
        "--config",
        str(toml),
        "--accounting",
        str(acct),
        *sets,
        wait_for="serving",
    )
    observer = Observer(ep)
    try:
        actors = [
            procs.start(
                "-m",
                "autoil.cli",
                "actor",
                "--cell",
                f"cell-{i}",
                "--env",
                "Lift",
                "--follow-resets",
                "--reset-fail-prob",
                str(fail_prob),
                "--episodes",
                str(episodes_per_cell),
                "--seed",
                str(seed),
                "--connect",
                ep,
                "--config",
                str(toml),
                "--spool",
                str(tmp / f"spool-{i}"),
            )
            for i, seed in enumerate(seeds)
        ]
        deadline = time.monotonic() + timeout_s
        for a in actors:
            a.wait(timeout=max(1.0, deadline - time.monotonic()))
        # the last tags and results reach the service (its accounting file, rewritten every
        # metrics interval, counts every episode and every result the observer saw)
        want = episodes_per_cell * len(seeds)
        wait_for(lambda: _accounted(acct, want, observer), 30.0, "the reset accounting")
        service.terminate()
        service.wait(timeout=20)
        seen_log = service.stdout.read()
        (tmp / "reset_service.log").write_text(seen_log)
        logs = [a.stdout.read() for a in actors]
        for a, log in zip(actors, logs):
            assert a.returncode == 0, log[-3000:]
    finally:
        observer.close()
    return observer.seen, json.loads(acct.read_text()), root
