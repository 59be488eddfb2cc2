"""One cell's credentials against the others, under the shipped rules and deploy defaults.

The secrets are what ``make_fleet_secrets.py --cells 2`` makes (the deploy recipes' command):
cell-0 and cell-1 each hold an identity of their own, and no shared actor credential exists.
Real processes: ``autoil router`` on the generated router config, ``autoil store`` and the
simulated robot driver of cell-1 (``actors.robot.sim_driver``, cell-1's identity); the reset
service runs in this process on its own credential (so the test reads its state), every client
over TLS through the router. The attacker is cell-0's identity, which tries what issue 39 found
one compromised cell could do to another:

- release an operator's e-stop on cell-1 and drive cell-1's robot;
- file an episode as cell-1 (or as a made-up cell that shares its prefix, ``cell``);
- fill the store's pending table so that cell-1's episodes are answered ``busy``;
- make the reset service reset cell-1 (a status naming cell-1 on its own key), complete that
  reset with a forged result, and grow the service with statuses of 2,000 made-up cells;
- hold cell-1's liveliness token;

and cell-1's *own* actor software releasing an operator's e-stop (only the operator releases).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bus.config import BusConfig
from bus.errors import BusError
from bus.keys import Keys
from bus.messages import (
    CellStatus,
    IngestAck,
    ResetResult,
    RobotActions,
    RobotEStop,
    RobotEStopRelease,
    RobotObs,
)
from bus.session import Bus, RemoteError
from episodes import store_client as sc
from episodes.synthetic import synthetic_episode
from reset_service.config import ResetConfig
from reset_service.service import ResetService
from tests.conftest import Procs, read_until, wait_for
from tests.faults.fleet import secure_router

FLEET = "cells"
K = Keys(FLEET)
FLOOD = 256
"""One-step first chunks cell-0 sends to fill the store's pending table (issue 39's attack)."""
MADE_UP = 2000
"""Statuses of made-up cells cell-0 sends to the reset service."""


def _client(out: Path, user: str, role: str, node: str) -> Bus:
    cfg = BusConfig(
        mode="client",
        zenoh_config=str(out / f"client-{user}.json5"),
        fleet=FLEET,
        query_timeout_s=3.0,
    )
    return Bus(cfg, role, node)


@pytest.fixture
def fleet(tmp_path: Path, procs: Procs) -> tuple[Path, subprocess.Popen]:
    out = secure_router(tmp_path, procs, FLEET, "--cells", "2")  # the deploy recipes' way
    assert not (out / "client-actor.json5").exists(), "a shared actor credential was made"
    bus_flags = ["--mode", "client", "--fleet", FLEET]
    procs.start(
        "-m",
        "autoil.cli",
        "store",
        "--root",
        str(tmp_path / "store"),
        *bus_flags,
        "--config",
        str(out / "client-store.json5"),
        "--set",
        f'store.checkpoint_public_key="{out / "checkpoint-signing.pub"}"',
        wait_for="serving",
        timeout_s=30,
    )
    driver = procs.start(
        "-m",
        "actors.robot.sim_driver",
        "--cell",
        "cell-1",
        "--hz",
        "50",
        *bus_flags,
        "--config",
        str(out / "client-actor-cell-1.json5"),
        wait_for="sim robot",
        timeout_s=30,
    )
    return out, driver


class Obs:
    """The newest observations of cell-1's robot (what its own actor would see)."""

    def __init__(self, bus: Bus):
        self.lock, self.items = threading.Lock(), []
        bus.subscribe(K.robot_obs("cell-1"), RobotObs, self._add)

    def _add(self, _k: str, obs: RobotObs) -> None:
        with self.lock:
            self.items.append(obs)

    def after(self, n: int) -> list[RobotObs]:
        with self.lock:
            return self.items[n:]

    def count(self) -> int:
        with self.lock:
            return len(self.items)

    def settled(self, n: int = 10) -> RobotObs:
        """The state ``n`` observations from now (the driver has handled what came before)."""
        start = self.count()
        wait_for(lambda: self.count() >= start + n, 10, f"{n} more observations of cell-1")
        return self.after(start + n - 1)[0]


def test_one_cell_cannot_act_for_another(fleet, tmp_path: Path, record) -> None:
    out, driver = fleet
    with (
        _client(out, "actor-cell-0", "actor", "cell-0") as cell0,
        _client(out, "actor-cell-1", "actor", "cell-1") as cell1,
        _client(out, "operator", "operator", "op") as op,
        _client(out, "reset", "reset", "reset-0") as reset_bus,
    ):
        wait_for(lambda: ("store", "store-0") in op.alive(), 20, "the store on the bus")
        wait_for(lambda: ("robot-driver", "cell-1") in op.alive(), 20, "cell-1's driver")
        obs = Obs(cell1)
        seen_ctl: list[str] = []
        op.subscribe(K.robot_estop("cell-0"), RobotEStop, lambda _k, m: seen_ctl.append(m.reason))

        # --- e-stop and robot: an operator stops cell-1; cell-0 tries to release and drive it
        op.put(K.robot_estop("cell-1"), RobotEStop("cell-1", True, "operator stop", "operator"))
        wait_for(lambda: obs.settled(1).estopped, 10, "cell-1 e-stopped by the operator")
        eef = np.array(obs.settled(1).obs["eef_pos"])
        release = RobotEStop("cell-1", False, "forged release", "operator")
        actions = RobotActions(
            cell="cell-1",
            seq=1,
            actions=np.full((20, 7), 0.5, np.float32),
            t_ns=np.arange(20, dtype=np.int64) + time.monotonic_ns(),
        )
        attempts = {
            K.robot_estop("cell-1"): release,
            K.robot_estop_release("cell-1"): RobotEStopRelease("cell-1", by="mallory"),
            K.robot_actions("cell-1"): actions,
        }
        for key, msg in attempts.items():
            cell0.put(key, msg)
        # the same session's later put on its own key: once it is through, so are the above
        cell0.put(K.robot_estop("cell-0"), RobotEStop("cell-0", True, "ctl"))
        wait_for(lambda: "ctl" in seen_ctl, 10, "cell-0's control put")
        state = obs.settled()
        assert state.estopped and np.array_equal(state.obs["eef_pos"], eef), "cell-0 reached it"
        # cell-1's own actor software may engage but not release the operator's stop
        cell1.put(K.robot_estop("cell-1"), RobotEStop("cell-1", False, "actor release"))
        assert obs.settled(20).estopped, "the cell's own actor released an operator's e-stop"
        # the operator's release (the command a person runs), naming who released it
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "autoil.cli",
                "estop",
                "cell-1",
                "--release",
                "--by",
                "alice",
                "--reason",
                "cell checked",
                "--mode",
                "client",
                "--fleet",
                FLEET,
                "--config",
                str(out / "client-operator.json5"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 0, res.stdout + res.stderr
        wait_for(lambda: not obs.settled(1).estopped, 10, "the operator's release")
        said: list[str] = []
        assert read_until(driver, "released by alice", 10, said), "".join(said)[-2000:]

        # --- the store: episodes filed as another cell; a flood of first chunks
        forged = {
            "as cell-1": synthetic_episode("cell-0-as-1", 5),
            "as the made-up cell 'cell'": synthetic_episode("cell-0-as-cell", 5),
        }
        forged["as cell-1"] = _as_cell(forged["as cell-1"], "cell-1", True)
        forged["as the made-up cell 'cell'"] = _as_cell(
            forged["as the made-up cell 'cell'"], "cell"
        )
        refusals = {}
        for why, ep in forged.items():
            (chunk,) = sc.episode_chunks(ep, 10)
            ack = cell0.query(K.ingest("cell-0", chunk.episode_id, 0), chunk, IngestAck)
            assert ack.status == "rejected" and "cell" in ack.reason, (why, ack)
            refusals[why] = ack.reason
        with pytest.raises(BusError):  # on cell-1's own key: the router lets nothing through
            forged_1 = _as_cell(synthetic_episode("cell-1-forged", 5), "cell-1", True)
            sc.send_episode(cell0, forged_1, timeout_s=2)
        busy = []
        for i in range(FLOOD):
            first = sc.episode_chunks(synthetic_episode(f"cell-0-flood-{i}", 2), 1)[0]
            try:
                sc.send_chunk(cell0, first, 5, cell="cell-0")
            except RemoteError as exc:
                assert exc.code == "busy", exc
                busy.append(str(exc))
        assert busy and all("max_pending_episodes_per_cell" in b for b in busy), busy[:2]
        victim = synthetic_episode("cell-1-after-flood", 5)
        victim = _as_cell(victim, "cell-1")
        ack = sc.send_episode(cell1, victim, timeout_s=5)
        assert ack.status == "committed", ack  # cell-0's flood slowed only cell-0
        rows = {r.episode_id: r.cell for r in sc.list_episodes(op)}
        assert rows == {"cell-1-after-flood": "cell-1"}, rows

        # --- the reset service: statuses and results naming another cell, made-up cells
        svc = ResetService(reset_bus, ResetConfig(accounting_path=str(tmp_path / "acc.json")))
        svc.start()
        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                svc.step(0.05)

        loop = threading.Thread(target=serve)
        loop.start()
        try:
            cell0.put(K.cell_status("cell-0"), CellStatus("cell-1", "ready"))
            cell0.put(K.reset_result("cell-0"), ResetResult("p-1", "cell-1", True, True, 0.1))
            for i in range(MADE_UP):
                cell0.put(K.cell_status("cell-0"), CellStatus(f"made-up-{i}", "ready"))
            cell0.put(K.cell_status("cell-0"), CellStatus("cell-0", "ready"))  # its own: served
            wait_for(lambda: "cell-0" in svc.cells, 20, "cell-0's own status served")
            wait_for(
                lambda: svc.refused["cell_mismatch"] >= MADE_UP + 2 - svc.dropped,
                20,
                "every status and result naming another cell refused",
            )
            assert set(svc.cells) == {"cell-0"}, sorted(svc.cells)[:5]
            assert set(svc.accounting.cells) <= {"cell-0"}, "accounting rows for other cells"
            # --- liveliness: cell-0 cannot hold cell-1's (or a service's) token
            tokens = [
                cell0.session.liveliness().declare_token(K.alive(r, n))
                for r, n in (("actor", "cell-7"), ("store", "store-9"))
            ]
            cell0.put(K.robot_estop("cell-0"), RobotEStop("cell-0", True, "ctl-2"))
            wait_for(lambda: "ctl-2" in seen_ctl, 10, "cell-0's second control put")
            assert not {("actor", "cell-7"), ("store", "store-9")} & set(op.alive())
            for t in tokens:
                t.undeclare()
        finally:
            stop.set()
            loop.join(10)
            svc.telemetry.close()
    record(
        "security",
        "one cell's identity against another cell and the services",
        "secrets as the deploy recipes make them (make_fleet_secrets.py --cells 2: no shared "
        "actor credential); router, store and cell-1's robot driver as processes, the reset "
        "service on its own credential; cell-0's identity: an e-stop release (engage=false and "
        "a RobotEStopRelease) and 20 actions on cell-1's robot after an operator's stop; "
        "cell-1's own actor releasing that stop; episodes filed as cell-1 and as the made-up "
        f"'cell'; {FLOOD} one-step first chunks; a status and a reset result naming cell-1 and "
        f"{MADE_UP} statuses of made-up cells on its own keys; liveliness tokens of another "
        "actor and a store",
        "cell-1 stayed stopped, its end effector where the stop left it, until the operator's "
        "`autoil estop --release --by alice` (logged by the driver); the store rejected both "
        f"forged episodes (cell_id) and answered {len(busy)} of the flood's chunks busy naming "
        "store.max_pending_episodes_per_cell, while cell-1's next episode committed at once; the "
        f"reset service refused {svc.refused['cell_mismatch']} messages naming another cell "
        f"and coordinates only cell-0 ({len(svc.cells)} state machine, no other accounting "
        "row); the forged tokens never appeared",
        acked=1,
        present=sum(c == "cell-1" for c in rows.values()),
        inputs=len(attempts) + 1 + len(forged) + 1 + FLOOD + 2 + MADE_UP + 2,
    )


def _as_cell(ep, cell: str, env_success: bool | None = None):
    import dataclasses

    meta = dataclasses.replace(ep.meta, cell=cell)
    if env_success is not None:
        meta = dataclasses.replace(meta, env_success=env_success)
    return dataclasses.replace(ep, meta=meta)
