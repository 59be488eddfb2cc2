from __future__ import annotations

import pytest

from bus.errors import InvalidId
from bus.keys import Keys, check_id


def test_keys_are_under_the_fleet_prefix() -> None:
    k = Keys("lab-1")
    assert k.ingest("c0", "c0-1", 3) == "autoil/lab-1/store/ingest/c0/c0-1/3"
    assert k.ingest_cell("autoil/lab-1/store/ingest/c0/c0-1/3") == "c0"
    for other in ("autoil/lab-2/store/ingest/c0/c0-1/3", "autoil/lab-1/store/ingest/c0-1/3"):
        assert k.ingest_cell(other) is None
    assert k.committed("ep-1") == "autoil/lab-1/store/committed/ep-1"
    assert k.tag("ep-1") == "autoil/lab-1/tags/ep-1"
    assert k.checkpoint("dp") == "autoil/lab-1/checkpoints/dp"
    assert k.reset_plan("c0") == "autoil/lab-1/reset/c0/plan"
    assert k.alive("actor", "c0") == "autoil/lab-1/alive/actor/c0"
    assert k.parse_alive("autoil/lab-1/alive/actor/c0") == ("actor", "c0")


@pytest.mark.parametrize("bad", ["*", "a*", "**", "a/b", "../etc", "$*", "a?b", "a#b", "", " "])
def test_ids_cannot_widen_keys_or_escape_dirs(bad: str) -> None:
    with pytest.raises(InvalidId):
        check_id(bad)
    with pytest.raises(InvalidId):
        Keys().ingest("c0", bad, 0)
    with pytest.raises(InvalidId):
        Keys().ingest(bad, "c0-1", 0)
    with pytest.raises(InvalidId):
        Keys(bad)


@pytest.mark.parametrize("seq", [-1, 2**31, True, "1", 1.0])
def test_bad_seq(seq: object) -> None:
    with pytest.raises(InvalidId):
        Keys().ingest("c", "e", seq)  # type: ignore[arg-type]


def test_parse_alive_rejects_other_fleets_and_shapes() -> None:
    for key in ("autoil/other/alive/a/b", "autoil/default/alive/a", "autoil/default/tags/x/y"):
        with pytest.raises(InvalidId):
            Keys().parse_alive(key)
