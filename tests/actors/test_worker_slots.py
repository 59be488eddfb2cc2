"""Collection workers that scale on one machine: without --cell/--spool each worker takes the
first free slot ``demo-<host>-<k>`` (its spool lock free), a restarted worker takes its slot back
and delivers what the spool held, and a real conflict names the fix (issue 17)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from actors import demo
from actors.sinks import claim_slot, default_spool_dir
from actors.spool import Spool, SpoolLocked
from episodes.store_client import list_episodes
from tests.actors.test_spool import episode
from tests.replay_store.conftest import store_factory  # noqa: F401 - a real store in this process

HOST = demo.host_cell()


@pytest.fixture(autouse=True)
def spool_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "spools"
    monkeypatch.setenv("AUTOIL_SPOOL_DIR", str(root))
    return root


def test_workers_in_one_process_take_slots_in_order_and_a_freed_slot_is_reclaimed() -> None:
    taken = [claim_slot(HOST, 2**20) for _ in range(3)]
    try:
        assert [cell for cell, _ in taken] == [f"{HOST}-0", f"{HOST}-1", f"{HOST}-2"]
        assert [s.root for _, s in taken] == [default_spool_dir(c) for c, _ in taken]
        taken[0][1].close()  # worker 0 stops
        cell, spool = claim_slot(HOST, 2**20)
        taken[0] = (cell, spool)
        assert cell == f"{HOST}-0"  # the restarted worker gets the lowest free slot
        with pytest.raises(SpoolLocked, match=f"process {os.getpid()}"):
            Spool(default_spool_dir(f"{HOST}-1"))  # the holder is named
    finally:
        for _, s in taken:
            s.close()


def test_all_slots_held_is_an_error_naming_them() -> None:
    held = [claim_slot(HOST, 2**20, max_slots=2) for _ in range(2)]
    try:
        with pytest.raises(SpoolLocked, match="all 2 worker slots"):
            claim_slot(HOST, 2**20, max_slots=2)
    finally:
        for _, s in held:
            s.close()


def _demo(port: int, fleet: str, *extra: str) -> list[str]:
    return [
        "--env",
        "Lift",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--fleet",
        fleet,
        "--deliver-timeout",
        "30",
        *extra,
    ]


def test_a_second_worker_beside_a_first_gets_its_own_slot(store_factory, capsys) -> None:
    store = store_factory()
    fleet = f"t{store.port}"
    _, first = claim_slot(HOST, 2**20)  # a first worker holds slot 0
    try:
        rc = demo.main(_demo(store.port, fleet, "--episodes", "1", "--max-steps", "5"))
    finally:
        first.close()
    out = capsys.readouterr()
    assert rc == 0, out.err[-2000:]
    summary = json.loads(out.out.strip().splitlines()[-1])
    assert summary["cell"] == f"{HOST}-1" and summary["delivered"] is True
    assert summary["spool"] == str(default_spool_dir(f"{HOST}-1"))
    rows = list_episodes(store.client)
    assert [(r.episode_id, r.cell) for r in rows] == [(summary["episode_ids"][0], f"{HOST}-1")]


def test_a_restarted_worker_reclaims_its_slot_and_delivers_its_spool(store_factory, capsys) -> None:
    left = episode(f"{HOST}-0-left-behind")  # sealed in slot 0's spool by a worker that died
    with Spool(default_spool_dir(f"{HOST}-0")) as spool:
        spool.append_episode(left)
    store = store_factory()
    rc = demo.main(_demo(store.port, f"t{store.port}", "--episodes", "0"))
    out = capsys.readouterr()
    assert rc == 0, out.err[-2000:]
    summary = json.loads(out.out.strip().splitlines()[-1])
    assert summary["cell"] == f"{HOST}-0" and summary["delivered"] is True
    assert [r.episode_id for r in list_episodes(store.client)] == [left[0].episode_id]


def test_an_explicit_cell_held_by_another_worker_names_the_fix(capsys) -> None:
    with Spool(default_spool_dir("cell-a")):
        rc = demo.main(["--env", "Lift", "--connect", "tcp/127.0.0.1:9", "--cell", "cell-a"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "is in use" in err and "another worker holds it" in err
    assert "pass --cell NAME" in err and "stop that worker" in err
