"""The report counts and names the rollouts a training left out for want of a usable tag."""

from __future__ import annotations

from autoil.results import left_out


def test_counts_and_names_from_the_train_record() -> None:
    tr = {
        "untagged_skipped_ids": ["a-1"],
        "error_skipped_ids": ["a-2", "a-3"],
        "metrics": {"data/untagged_skipped": 1.0, "data/error_skipped": 2.0},
    }
    d = left_out.left_out_of(tr)
    assert (d["untagged_skipped"], d["error_skipped"]) == (1, 2)
    assert d["error_skipped_ids"] == ["a-2", "a-3"] and d["error_skipped_by_learner"] == 2
    assert left_out.cell(d) == "1, 2"
    text = "\n".join(left_out.lines([{"version": "v1", "data": d}]))
    assert "`v1` left out 1 untagged: `a-1`" in text
    assert "`v1` left out 2 tagged error: `a-2`, `a-3`" in text


def test_an_older_run_reads_not_recorded_and_none_left_out_adds_no_lines() -> None:
    old = left_out.left_out_of({"metrics": {}})
    assert old["untagged_skipped"] is None and left_out.cell(old) == "-, -"
    none = left_out.left_out_of({"untagged_skipped_ids": [], "error_skipped_ids": []})
    assert left_out.cell(none) == "0, 0"
    assert left_out.lines([{"version": "v0", "data": old}, {"version": "v1", "data": none}]) == []
