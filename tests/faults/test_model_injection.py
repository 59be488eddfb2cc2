"""Initial states from the store are data, not code: a stored state's ``model_xml`` never reaches
MuJoCo's XML loader.

An episode uploaded by cell-0 with a crafted ``initial_state.model_xml`` (an ``<include>`` of a
local file, an altered body, another seed's model, a model with no seed to rebuild it from) is
refused by the cell that is asked to restore it: the cell rebuilds its own model from its config
and the state's seed, compares the canonical model digests and applies only the state vectors.
The reset result names the plan, the target and what differed; the cell goes on. An honest
stored state still restores bit for bit (in a cell built with another seed).
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from actors.actor import ActorConfig, run
from actors.reset_exec import ResetExecConfig, ResetExecutor
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from actors.sim.wire import to_wire
from actors.sinks import StoreDelivery
from bus import messages as m
from bus.config import BusConfig
from episodes.format import Episode
from episodes.store_client import send_episode
from tests.conftest import Procs, read_until

PAYLOAD = (
    '<mujoco><worldbody><body name="injected_payload" pos="0 0 3"><geom type="sphere" '
    'size="0.01" contype="0" conaffinity="0"/></body></worldbody></mujoco>'
)


def wait(pred, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def including(xml: str, path: Path) -> str:
    """``xml`` with an ``<include>`` of the local file ``path`` (MuJoCo opens it on load)."""
    i = xml.index("<worldbody")
    return f'{xml[:i]}<include file="{path}"/>{xml[i:]}'


def crafted_episode(cell: RobosuiteCell, episode_id: str, state: m.InitialState) -> Episode:
    """A two-step failed episode of cell-0 that starts from ``state``."""
    obs = cell.get_obs()
    steps = m.StepBlock(
        t_ns=np.arange(2, dtype=np.int64),
        actions=np.zeros((2, cell.action_dim)),
        obs={k: np.stack([v, v]) for k, v in obs.items()},
        states=np.stack([cell.sim_state()] * 2),
    )
    meta = m.EpisodeMeta(
        episode_id=episode_id,
        task="Lift",
        cell="cell-0",
        source="autonomous",
        n_steps=2,
        env_success=False,
    )
    return Episode(meta=meta, steps=steps, initial_state=state)


def rollout(cell: RobosuiteCell, actions: np.ndarray) -> np.ndarray:
    """(N+1, S) sim states stepping ``actions`` (N, Da) from where ``cell`` is."""
    rows = [cell.sim_state()]
    for a in actions:
        cell.exec_actions(a[None], np.zeros(1, dtype=np.int64))
        rows.append(cell.sim_state())
    return np.stack(rows)


def plan(plan_id: str, target_id: str, target: m.InitialState | None, **params: str):
    return m.ResetPlan(
        plan_id=plan_id,
        cell="cell-1",
        primitive="restore_state",
        target_id=target_id,
        target=target,
        params=params,
    )


def test_stored_states_with_foreign_models_are_refused_by_the_cell(tmp_path: Path, record) -> None:
    """The executor with a real Lift cell: four crafted targets refused by name, the cell
    usable after each; an honest stored state of another cell restored bit for bit."""
    (tmp_path / "payload.xml").write_text(PAYLOAD)
    other = RobosuiteCell(SimCellConfig(task="Lift", seed=7))  # cell-0: where states come from
    cell = RobosuiteCell(SimCellConfig(task="Lift", seed=0))  # cell-1: asked to restore them
    ex = ResetExecutor(cell, "cell-1", ResetExecConfig())
    try:
        actions = np.random.default_rng(1).uniform(-1, 1, (15, cell.action_dim))
        other.reset(seed=5)
        honest = to_wire(other.capture_initial_state())
        recorded = rollout(other, actions)
        other.reset(seed=6)
        seed6_xml = other.capture_initial_state().model_xml
        attacks = {
            "include of a local file": replace(
                honest, model_xml=including(honest.model_xml, tmp_path / "payload.xml")
            ),
            "cube size altered": replace(
                honest, model_xml=honest.model_xml.replace('size="0.02', 'size="0.09', 1)
            ),
            "another seed's model": replace(honest, model_xml=seed6_xml),
            "no seed to rebuild from": replace(
                honest, seed=None, model_xml=honest.model_xml.replace("cube", "kube")
            ),
        }
        for i, (name, target) in enumerate(attacks.items()):
            out = ex.run(plan(f"p{i}", f"ep-crafted-{i}", target))
            r = out.result
            assert not r.ok and not r.verified and out.state is None, (name, r)
            assert f"refused target ep-crafted-{i} of plan p{i}" in r.reason, (name, r.reason)
            assert "model" in r.reason and "line" in r.reason, (name, r.reason)
            with pytest.raises(ValueError):  # MuJoCo never compiled the payload
                cell.env.sim.model.body_name2id("injected_payload")
            again = ex.run(plan(f"s{i}", "seed-3", None, seed="3"))  # the cell goes on
            assert again.result.ok and again.result.verified, (name, again.result)
        out = ex.run(plan("ph", "ep-honest", honest))
        assert out.result.ok and out.result.verified, out.result
        assert np.array_equal(out.state.flat_state, honest.flat_state)
        assert np.array_equal(
            out.state.extra["integration_state"], honest.extra["integration_state"]
        )
        replayed = rollout(cell, actions)
        assert np.array_equal(replayed, recorded), "an honest stored state did not replay exactly"
    finally:
        ex.close()
        cell.close()
        other.close()
    record(
        "security",
        "stored initial state with a crafted model XML",
        f"{len(attacks)} reset plans to a real Lift cell whose target is an honest stored state "
        f"with its model_xml crafted ({', '.join(attacks)})",
        "every one refused by name (plan, target, the first difference), MuJoCo never compiled "
        "the include, the cell ran a seeded plan after each; the honest state restored in a "
        "cell of another seed and replayed bit for bit",
        inputs=len(attacks) + 1,
    )


def test_a_crafted_model_in_a_failed_episode_never_reaches_the_next_cell(
    store_factory, procs: Procs, tmp_path: Path, record
) -> None:
    """The issue's path: cell-0 uploads a failed episode whose initial state includes a local
    file; the reset service (``explicit_from_failures``) plans cell-1's reset to it; the actor of
    cell-1 refuses it, reports why and keeps answering plans (the operator's check plan)."""
    s = store_factory()
    client = s.client
    (tmp_path / "payload.xml").write_text(PAYLOAD)
    attacker = RobosuiteCell(SimCellConfig(task="Lift", seed=0))
    try:
        attacker.reset(seed=5)
        honest = to_wire(attacker.capture_initial_state())
        crafted = replace(honest, model_xml=including(honest.model_xml, tmp_path / "payload.xml"))
        ack = send_episode(client, crafted_episode(attacker, "crafted-0", crafted))
        assert ack.status == "committed", ack
    finally:
        attacker.close()

    results: list[m.ResetResult] = []
    committed: list[m.EpisodeMeta] = []
    plans: list[m.ResetPlan] = []
    k = client.keys
    client.subscribe(k.reset_results_all(), m.ResetResult, lambda _k, r: results.append(r))
    client.subscribe(k.reset_plans_all(), m.ResetPlan, lambda _k, p: plans.append(p))
    client.subscribe(k.committed_all(), m.EpisodeCommitted, lambda _k, c: committed.append(c.meta))

    def resolve(_k: str, req: m.OperatorRequest) -> None:  # the operator sets the scene
        client.put(
            k.operator_resolution(req.request_id),
            m.OperatorResolution(
                request_id=req.request_id, operator="t", seconds=0.1, t_unix_ns=time.time_ns()
            ),
        )

    client.subscribe(k.operator_requests_all(), m.OperatorRequest, resolve)
    endpoint = f"tcp/127.0.0.1:{s.port}"
    toml = tmp_path / "reset.toml"
    toml.write_text(
        '[reset]\ncells = ["cell-1"]\nexplicit_from_failures = true\nexplicit_fraction = 1.0\n'
        f'max_retries = 0\naccounting_path = "{tmp_path / "acct.json"}"\n'
    )
    service = procs.start(
        "-m", "autoil.cli", "reset", "--connect", endpoint, "--fleet", client.cfg.fleet,
        "--config", str(toml), "-v", wait_for="serving",
    )  # fmt: skip
    tag = m.Tag(
        episode_id="crafted-0",
        label="failure",
        score=0.0,
        detector="env",
        cell="cell-0",
        t_unix_ns=time.time_ns(),
    )
    # the success service's verdict on cell-0's upload, put again until the service has it (a
    # put before the router matched the service's new subscription reaches nobody)
    deadline, added = time.monotonic() + 60.0, False
    while not added and time.monotonic() < deadline:
        client.put(k.tag("crafted-0"), tag)
        added = read_until(service, "explicit initial state ep-crafted-0 added", 2.0)
    assert added, "the reset service never added the failed episode's initial state"
    cfg = ActorConfig(cell="cell-1", follow_resets=True, episodes=1, horizon=10, quality=0.0)
    bus_cfg = BusConfig(connect=(endpoint,), fleet=client.cfg.fleet)
    stop = threading.Event()
    with StoreDelivery(bus_cfg, "cell-1", tmp_path / "spool-1", 2**28) as store:
        died: list[BaseException] = []

        def actor_loop() -> None:
            try:
                run(cfg, store, stop, "h")
            except BaseException as exc:
                died.append(exc)

        actor = threading.Thread(target=actor_loop, daemon=True)
        actor.start()
        try:
            mine = lambda: [r for r in results if r.cell == "cell-1"]  # noqa: E731
            assert wait(lambda: any(r.ok for r in mine()), 60.0), results
            first = mine()[0]
            assert not first.ok and not first.verified, first
            assert "refused target ep-crafted-0" in first.reason and "model" in first.reason, first
            assert first.details.get("refused_target") == "ep-crafted-0", first
            # the service dropped the refused target: the operator's check plan and every later
            # plan drew another (no refuse -> operator -> refuse loop)
            crafted_plans = [p for p in plans if p.target_id == "ep-crafted-0"]
            assert len(crafted_plans) == 1, [p.target_id for p in plans]
            # the actor took the next plan: alive, or done with its one episode, never crashed
            assert not died, f"the actor died on a crafted state: {died[0]!r}"
        finally:
            stop.set()
            actor.join(timeout=30)
    record(
        "security",
        "crafted model XML in a failed episode, targeted by failure-guided resets",
        "cell-0 uploads a failed Lift episode whose initial_state.model_xml includes a local "
        "file; the reset service (explicit_from_failures, fraction 1) plans cell-1's reset to it; "
        "cell-1 is a real in-process actor following resets",
        "cell-1 refused the target, naming it and the model difference; the reset service "
        "dropped it for good (one plan ever targeted it; the operator's check plan drew "
        "another, which cell-1 restored); the actor did not crash",
        inputs=1,
    )
