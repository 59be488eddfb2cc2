"""docs/STUDY.md follows the one rule for "resolved" that the code uses
(:func:`autoil.results.stats.resolved`: the paired difference's 95 % interval excludes 0): every
signed difference printed with its interval is bold exactly when it is resolved (issue 40: bold
marks and counts had drifted, some by McNemar p). Printed bounds are rounded, so their sign
decides: ``[-0.30, -0.00]`` excludes 0 (the upper bound was below it), ``[-0.00, +0.27]`` does
not."""

from __future__ import annotations

import re

from autoil.results.stats import resolved
from tests.conftest import REPO

NUM = r"[+\-−]\d*\.\d+"
DIFF = re.compile(rf"({NUM}) \[({NUM}), ({NUM})\]")


def _printed(x: str) -> float:
    """A printed bound: its sign counts even when it rounds to 0 (-0.00 < 0 < +0.00)."""
    v = float(x.replace("−", "-"))
    return v if v != 0 else (-1e-9 if x[0] in "-−" else 1e-9)


def test_bold_marks_follow_the_resolved_rule() -> None:
    text = (REPO / "docs" / "STUDY.md").read_text()
    bold = [(m.start(), m.end()) for m in re.finditer(r"\*\*(.+?)\*\*", text)]
    wrong = []
    for m in DIFF.finditer(text):
        is_bold = any(a <= m.start() and m.end() <= b for a, b in bold)
        if is_bold != resolved(_printed(m.group(2)), _printed(m.group(3))):
            line = text.count("\n", 0, m.start()) + 1
            wrong.append(f"line {line}: {m.group(0)} {'bold' if is_bold else 'plain'}")
    assert not wrong, wrong
    assert len(list(DIFF.finditer(text))) > 50  # the tables were read


def test_the_rule_reads_rounded_bounds_by_sign() -> None:
    assert resolved(_printed("-0.30"), _printed("-0.00"))
    assert not resolved(_printed("-0.00"), _printed("+0.27"))
    assert resolved(_printed("+0.00"), _printed("+0.20"))
