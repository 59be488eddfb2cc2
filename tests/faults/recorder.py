"""The reliability recorder: every fault, attack and at-least-once case writes what it tried and
what happened.

Each test calls ``record(...)`` once its assertions passed; a failing test of a suite in
``SUITES`` is recorded as failed (tests/conftest.py's report hook). Records are JSON lines in
``$AUTOIL_FAULTS_RESULTS`` (default ``runs/faults/``); at the end of the session
:mod:`tests.faults.report` renders them into ``runs/faults/RELIABILITY.md``, and into the
repository's ``RELIABILITY.md`` when ``AUTOIL_WRITE_RELIABILITY=1`` (``make test-faults`` sets it).
``AUTOIL_LONG_FAULTS=1`` selects the long variants (more kill points, longer fuzzing).

The fixtures are registered by tests/conftest.py, so suites outside tests/faults (the ACL
wildcard attacks, at-least-once tagging) record into the same file.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LONG = os.environ.get("AUTOIL_LONG_FAULTS") == "1"
RESULTS = Path(os.environ.get("AUTOIL_FAULTS_RESULTS") or REPO / "runs" / "faults")
WORKER = os.environ.get("PYTEST_XDIST_WORKER")
"""Set when ``make test`` runs the suite on several pytest-xdist workers: each keeps its own
records (and partial report), so no worker truncates or renders another's."""
RECORDS = RESULTS / (f"results-{WORKER}.jsonl" if WORKER else "results.jsonl")
SUITES = (
    "tests/faults/",
    "tests/bus/test_acl_wildcards.py",
    "tests/bus/test_acl_cells.py",
    "tests/success/test_at_least_once.py",
)
"""What ``make test-faults`` runs and RELIABILITY.md reports."""


def _append(rec: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RECORDS, "a") as f:
        f.write(json.dumps(rec, sort_keys=True) + "\n")


@pytest.fixture(scope="session")
def fault_session() -> Iterator[None]:
    """Starts this session's records empty and renders them at its end."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    RECORDS.write_text("")
    yield
    from tests.faults.report import render

    text = render(RECORDS, long=LONG)
    (RESULTS / (f"RELIABILITY-{WORKER}.md" if WORKER else "RELIABILITY.md")).write_text(text)
    if os.environ.get("AUTOIL_WRITE_RELIABILITY") == "1" and not WORKER:
        (REPO / "RELIABILITY.md").write_text(text)


@pytest.fixture
def record(request: pytest.FixtureRequest, fault_session: None) -> Callable[..., None]:
    """``record(category, fault, how, outcome, acked=, present=, inputs=)``; *lost* is
    ``acked - present`` (both counted by the test)."""
    t0 = time.monotonic()

    def rec(
        category: str,
        fault: str,
        how: str,
        outcome: str,
        *,
        acked: int | None = None,
        present: int | None = None,
        inputs: int | None = None,
    ) -> None:
        lost = None if acked is None or present is None else acked - present
        _append(
            {
                "test": request.node.nodeid,
                "category": category,
                "fault": fault,
                "how": how,
                "outcome": outcome,
                "acked": acked,
                "present": present,
                "lost": lost,
                "inputs": inputs,
                "passed": True,
                "wall_s": round(time.monotonic() - t0, 1),
                "long": LONG,
            }
        )

    return rec


def record_failure(report: pytest.TestReport) -> None:
    """A failed test of one of the ``SUITES`` becomes a FAILED row, a skipped one a SKIPPED row
    that says why (a case that did not run is not a case that passed)."""
    if not report.nodeid.replace("\\", "/").startswith(SUITES):
        return
    if report.failed:
        _append(
            {
                "test": report.nodeid,
                "category": "FAILED",
                "fault": report.nodeid,
                "how": report.when,
                "outcome": str(report.longrepr)[-300:],
                "passed": False,
                "long": LONG,
            }
        )
    elif report.skipped and "test_zz_record" not in report.nodeid:  # the tallies: not cases
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        _append(
            {
                "test": report.nodeid,
                "category": "SKIPPED",
                "fault": report.nodeid,
                "how": "not run",
                "outcome": reason.removeprefix("Skipped: ")[:300],
                "passed": None,
                "long": LONG,
            }
        )
