"""The fault-injection suite's recorder: every case writes what it tried and what happened.

Each test calls ``record(...)`` once its assertions passed; a failing test is recorded as
failed by the report hook below. Records are JSON lines in ``$AUTOIL_FAULTS_RESULTS`` (default
``runs/faults/``); at the end of the session :mod:`tests.faults.report` renders them into
``runs/faults/RELIABILITY.md``, and into the repository's ``RELIABILITY.md`` when
``AUTOIL_WRITE_RELIABILITY=1`` (``make test-faults`` sets it). ``AUTOIL_LONG_FAULTS=1`` selects the
long variants (more kill points, longer fuzzing).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.replay_store.conftest import store_factory  # noqa: F401 - the shared fixture

LONG = os.environ.get("AUTOIL_LONG_FAULTS") == "1"
RESULTS = Path(os.environ.get("AUTOIL_FAULTS_RESULTS") or REPO / "runs" / "faults")
WORKER = os.environ.get("PYTEST_XDIST_WORKER")
"""Set when ``make test`` runs the suite on several pytest-xdist workers: each keeps its own
records (and partial report), so no worker truncates or renders another's."""
RECORDS = RESULTS / (f"results-{WORKER}.jsonl" if WORKER else "results.jsonl")
_recorded: set[str] = set()


def _append(rec: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RECORDS, "a") as f:
        f.write(json.dumps(rec, sort_keys=True) + "\n")


@pytest.fixture(scope="session", autouse=True)
def _fault_session() -> Iterator[None]:
    RESULTS.mkdir(parents=True, exist_ok=True)
    RECORDS.write_text("")
    yield
    from tests.faults.report import render

    text = render(RECORDS, long=LONG)
    (RESULTS / (f"RELIABILITY-{WORKER}.md" if WORKER else "RELIABILITY.md")).write_text(text)
    if os.environ.get("AUTOIL_WRITE_RELIABILITY") == "1" and not WORKER:
        (REPO / "RELIABILITY.md").write_text(text)


@pytest.fixture
def record(request: pytest.FixtureRequest) -> Callable[..., None]:
    """``record(category, fault, how, outcome, acked=, present=, lost=, inputs=)``."""
    t0 = time.monotonic()

    def rec(category: str, fault: str, how: str, outcome: str, *, acked: int | None = None,
            present: int | None = None, lost: int | None = None, inputs: int | None = None) -> None:  # fmt: skip
        _recorded.add(request.node.nodeid)
        _append({"test": request.node.nodeid, "category": category, "fault": fault, "how": how,
                 "outcome": outcome, "acked": acked, "present": present, "lost": lost,
                 "inputs": inputs, "passed": True, "wall_s": round(time.monotonic() - t0, 1),
                 "long": LONG})  # fmt: skip

    return rec


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.failed and "tests/faults/" in report.nodeid.replace("\\", "/"):
        _append({"test": report.nodeid, "category": "FAILED", "fault": report.nodeid,
                 "how": report.when, "outcome": str(report.longrepr)[-300:], "passed": False,
                 "long": LONG})  # fmt: skip
