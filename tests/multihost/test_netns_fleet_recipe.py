"""The recipe on a fleet across hosts (``[recipe] cells = "fleet"``): a router, a services host
(store, success service, learner and the ``autoil run --connect`` conductor) and three cell
hosts, each its own network namespace; cells-a runs two cells, cells-b and cells-c one each. In
the middle of an evaluation trial cells-b's cable is pulled (and plugged back in later) and
cell-c is killed with SIGKILL. The run completes, every evaluation seed counts once, what the
cut-off cell delivers afterwards is kept as a duplicate and not counted, nothing a cell reported
is lost, and the report names which cell ran how many trials. ``make test-multihost``."""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.multihost.conftest import LONG, namespace_lan
from tests.multihost.fleet import Fleet, autoil, make_transport
from tests.multihost.netns import NetnsLan
from tests.recipe.test_fleet import FLEET, join_args

HOSTS = ("router", "store", "cells-a", "cells-b", "cells-c")
"""The services host is "store": store, success service, learner and the conductor."""
CELLS = {"cell-a": "cells-a", "cell-x": "cells-a", "cell-b": "cells-b", "cell-c": "cells-c"}
"""cell -> host; over TLS each joins under its own identity (CELL_IDENTITIES)."""


@pytest.fixture
def lan5() -> Iterator[NetnsLan]:
    yield from namespace_lan(HOSTS)


def _reported(fleet: Fleet, cell: str) -> set[str]:
    out = set()
    for line in fleet.log(cell).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[0] == f"{cell}:" and parts[1] == "trial":
            out.add(parts[3])
    return out


def _stored(root: Path) -> set[str]:
    return {p.stem for p in (root / "episodes").rglob("*.mcap")}


@pytest.mark.multihost
@pytest.mark.skipif(not LONG, reason="~1 min each: make test-multihost (AUTOIL_MULTIHOST_LONG=1)")
@pytest.mark.parametrize("transport", ["tls", "tcp"])
def test_fleet_recipe_across_hosts_with_a_cut_link_and_a_killed_cell(
    lan5: NetnsLan, tmp_path: Path, transport: str
) -> None:
    secrets = tmp_path / "secrets"
    fleet = Fleet(lan=lan5, transport=make_transport(transport, lan5, secrets), work=tmp_path)
    t = fleet.transport
    tls = transport == "tls"  # signed checkpoints and one credential per role (and cell)
    sign = ["--set", f'learner.signing_key="{secrets / "checkpoint-signing.key"}"'] if tls else []
    verify = ["--set", f'actor.checkpoint_public_key="{secrets / "checkpoint-signing.pub"}"']
    try:
        root = fleet.start_services(success=True)  # router; store (keeps signed only) + success
        svc = lan5["store"]
        fleet.start(
            "learner",
            svc,
            autoil(
                "learner",
                "--config",
                str(FLEET),
                "--work-dir",
                str(tmp_path / "learner"),
                *t.client_flags("learner"),
                *sign,
            ),
            "serving",
            timeout_s=120,
        )
        if tls:  # one identity per role: the conductor operator, the cells actor (or their own)
            bus = ["--fleet-secrets", str(secrets)]
            router = f"tls/{lan5['router'].ip}:7447"
        else:
            flags = t.client_flags("operator")
            bus = ["--zenoh-config", flags[flags.index("--config") + 1]]
            router = flags[flags.index("--connect") + 1]
        out = tmp_path / "run"
        run = fleet.start(
            "run", svc, autoil("run", str(FLEET), "--out", str(out), "--connect", router, *bus)
        )
        for cell, host in CELLS.items():
            fleet.start(
                cell,
                lan5[host],
                autoil(
                    *join_args(cell, FLEET, tmp_path / f"spool-{cell}"),
                    *t.cell_flags(cell),
                    *(verify if tls else []),
                ),
            )
        for cell in CELLS:
            fleet.wait_for(cell, "joining the recipe", 180)
        fleet.wait_for("cell-b", "running trial eval-", 400)
        lan5["cells-b"].cut()
        fleet.wait_for("cell-c", "running trial eval-", 400)
        fleet.procs["cell-c"].send_signal(signal.SIGKILL)
        fleet.wait_for("run", "cell-b's lease expired", 120)  # the cut outlasted the lease
        lan5["cells-b"].restore()
        assert run.wait(timeout=600) == 0, fleet.tail("run", 6000)
        rep = json.loads((out / "report.json").read_text())
        for p in rep["policies"]:
            ev = p["evaluation"]
            assert ev["trials"] == 6 and ev["trial_seeds"] == list(range(100_000, 100_006))
        assert len(rep["cells"]["by_cell"]) >= 3, rep["cells"]
        assert rep["cells"]["reissued"] >= 2, rep["cells"]  # cell-b's and cell-c's trials
        text = (out / "report.md").read_text()
        assert "## Cells" in text and "cell-x" in text
        # nothing acknowledged is lost; cell-b's spool delivers once its link is back
        want = set().union(*(_reported(fleet, c) for c in CELLS))
        deadline = time.monotonic() + 90
        while want - _stored(root) and time.monotonic() < deadline:
            time.sleep(1)
        assert not want - _stored(root), want - _stored(root)
    finally:
        fleet.stop()
