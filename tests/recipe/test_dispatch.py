"""The fleet recipe's dispatcher (autoil.recipe.dispatch) decision by decision: leases one trial at
a time, renews them from heartbeats that name them, puts back what a dead, cut-off or stalled cell
held, refuses a second process under one cell id, gives incompatible cells nothing and says why,
and counts each trial once. The bus is a stub here (the callbacks are called directly); the
loopback and multi-host tests run the same dispatcher over Zenoh (tests/recipe/test_fleet.py)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import pytest

from autoil.recipe.dispatch import Dispatcher
from autoil.recipe.fleet import trial_seeds
from bus.keys import Keys
from bus.messages import CellOffer, Heartbeat, LeaseRequest, Trial


class _Bus:
    keys = Keys("t")

    def queryable(self, *_a, **_k) -> None:
        pass

    def subscribe(self, *_a, **_k) -> None:
        pass

    def on_liveliness(self, *_a, **_k) -> None:
        pass


def _offer(cell: str, instance: str = "", **kw) -> CellOffer:
    base = dict(
        cell=cell, instance=instance or f"{cell}-1", task="Lift", action_space="delta", horizon=400
    )
    return CellOffer(**(base | kw))


def _trials(n: int, stage: str = "eval-0") -> list[Trial]:
    return [
        Trial(
            trial_id=f"{stage}-{100 + i}",
            run_id="r",
            stage=stage,
            seed=100 + i,
            policy="learned",
            source="evaluation",
            checkpoint_policy="dp",
            version="v1",
            horizon=60,
        )
        for i in range(n)
    ]


def _ask(d: Dispatcher, offer: CellOffer, **kw):
    return d._on_request(_Bus.keys.recipe_lease(offer.cell), LeaseRequest(offer=offer, **kw))


def _beat(d: Dispatcher, offer: CellOffer, trial: str = "", state: str = "running") -> None:
    msg = Heartbeat(
        role="actor",
        node_id=offer.cell,
        seq=1,
        interval_s=1.0,
        unix_ns=1,
        state=state,
        info={"instance": offer.instance, "trial": trial},
    )
    d._on_heartbeat("k", msg)


class Clock:
    """The dispatcher's clock in a test: time passes when the test says so."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, s: float) -> None:
        self.t += s


def _dispatcher(lease_s: float) -> Dispatcher:
    return Dispatcher(_Bus(), lease_s=lease_s, heartbeat=False, clock=Clock())


def _for(d: Dispatcher, seconds: float, each=lambda: None, step: float = 0.05) -> None:
    """``seconds`` of the dispatcher's time in steps: ``each()``, then a tick."""
    for _ in range(round(seconds / step)):
        each()
        d.tick({})
        d.clock.advance(step)


@pytest.fixture
def d() -> Dispatcher:
    return _dispatcher(0.5)


def test_trials_are_the_seed_blocks_of_the_local_cells() -> None:
    assert trial_seeds([2, 1, 0], [0, 10_000, 20_000]) == [0, 1, 10_000]


def test_one_trial_per_cell_at_a_time_in_seed_order(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(3), lambda _o, _t: "")
    a, b = _offer("cell-a"), _offer("cell-b")
    assert _ask(d, a).trial.seed == 100
    assert _ask(d, b).trial.seed == 101
    # asking again while holding a lease (the reply was lost) gets the same trial, not a second
    assert _ask(d, a).trial.seed == 100
    done = _ask(d, a, finished="eval-0-100", episode_id="ep-1")
    assert done.trial.seed == 102
    assert _ask(d, b).trial.seed == 101  # still its own
    nothing = _ask(d, _offer("cell-c"))
    assert nothing.trial is None and "every trial is taken" in nothing.reason
    assert d.tick({"eval-0-100": "cell-a", "eval-0-101": "cell-b", "eval-0-102": "cell-a"}) == 0
    assert d.placement()["cell-a"]["trials"] == 2
    assert "between stages" in _ask(d, b).reason


def test_a_lease_renewed_by_heartbeats_survives_and_a_silent_one_runs_again(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(2), lambda _o, _t: "")
    a, b = _offer("cell-a"), _offer("cell-b")
    assert _ask(d, a).trial.seed == 100
    assert _ask(d, b).trial.seed == 101
    _for(d, 1.2, lambda: _beat(d, a, "eval-0-100"))  # a keeps beating, b falls silent
    assert d.trials["eval-0-100"].state == "leased"
    assert d.trials["eval-0-101"].state == "pending"
    assert any("cell-b's lease expired" in e for e in d.take_events())
    c = _offer("cell-c")
    assert _ask(d, c).trial.seed == 101  # at the head of the queue: it runs next, elsewhere
    assert d.reissued() == 1


def test_a_stalled_cell_loses_its_lease(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    a = _offer("cell-a")
    _ask(d, a)
    _for(d, 1.0, lambda: _beat(d, a, "eval-0-100", state="stalled"))
    assert d.trials["eval-0-100"].state == "pending"


def test_a_heartbeat_of_another_instance_or_trial_renews_nothing(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    a = _offer("cell-a")
    _ask(d, a)
    forged = replace(a, instance="other-1")
    _for(d, 1.0, lambda: (_beat(d, forged, "eval-0-100"), _beat(d, a, "eval-0-999")))
    assert d.trials["eval-0-100"].state == "pending"


def test_a_cell_whose_token_drops_loses_its_trial_before_the_lease_ends() -> None:
    d = _dispatcher(60.0)
    d.open_stage("eval-0", _trials(2), lambda _o, _t: "")
    a, b = _offer("cell-a"), _offer("cell-b")
    _ask(d, a), _ask(d, b)
    d.clock.advance(1.0)
    d._on_token("actor", "cell-a", False)  # a died
    d._on_token("actor", "cell-b", False)  # b's twin exited; b itself beats on
    _for(d, 3.0, lambda: _beat(d, b, "eval-0-101"))  # past the 2.5 s grace
    assert d.trials["eval-0-100"].state == "pending"  # well before the 60 s lease
    assert d.trials["eval-0-101"].state == "leased"
    assert any("cell-a is gone" in e for e in d.take_events())


def test_a_finished_trial_waits_for_its_commit_while_its_cell_lives(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    a = _offer("cell-a")
    _ask(d, a)
    _ask(d, a, finished="eval-0-100", episode_id="ep-1")
    assert d.trials["eval-0-100"].state == "delivering"
    _for(d, 1.0, lambda: _beat(d, a))  # alive, its spool still sending
    assert d.trials["eval-0-100"].state == "delivering"
    d.clock.advance(0.6)  # silent: died before the store acknowledged
    d.tick({})
    assert d.trials["eval-0-100"].state == "pending"


def test_a_second_process_under_one_cell_id_is_refused_until_the_first_is_gone(
    d: Dispatcher,
) -> None:
    d.open_stage("eval-0", _trials(2), lambda _o, _t: "")
    first, second = _offer("cell-a", "111-a"), _offer("cell-a", "222-b")
    assert _ask(d, first).trial.seed == 100
    no = _ask(d, second)
    assert no.refused and "in use by another running actor" in no.reason
    d.clock.advance(0.6)  # the first is gone (no request, no heartbeat): the new one takes over
    yes = _ask(d, second)
    assert not yes.refused and yes.trial.seed == 100  # the lost trial, first in the queue
    assert d.trials["eval-0-100"].instance == "222-b"


def test_a_hello_checks_the_id_and_leases_nothing(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    first = _offer("cell-a", "111-a")
    assert _ask(d, first).trial.seed == 100
    twin = d._on_request(
        _Bus.keys.recipe_lease("cell-a"),
        LeaseRequest(offer=_offer("cell-a", "222-b", policies=()), hello=True),
    )
    assert twin.refused
    other = d._on_request(
        _Bus.keys.recipe_lease("cell-b"),
        LeaseRequest(offer=_offer("cell-b", policies=()), hello=True),
    )
    assert not other.refused and other.trial is None
    assert d.cells["cell-b"].trial == "" and d.trials["eval-0-100"].cell == "cell-a"


def test_an_incompatible_cell_gets_nothing_and_is_told_why(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda o, _t: "" if o.task == "Lift" else f"task {o.task}")
    can = _offer("cell-can", task="Can")
    reply = _ask(d, can)
    assert reply.trial is None and reply.reason == "task Can"
    assert any("cell-can gets no trials of eval-0: task Can" in e for e in d.take_events())
    assert d.refusals() == {"cell-can": "task Can"}  # what the stage repeats while it waits
    assert _ask(d, _offer("cell-lift")).trial.seed == 100


def test_a_cell_that_gives_a_trial_back_gets_no_more_of_that_checkpoint(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(2), lambda _o, _t: "")
    a, b = _offer("cell-a"), _offer("cell-b")
    _ask(d, a)
    back = _ask(d, a, finished="eval-0-100", failed="SpecMismatch: images 96x96")
    assert back.trial is None and "gave back a trial of dp.v1" in back.reason
    assert _ask(d, b).trial.seed == 100


def test_a_late_finish_after_the_lease_moved_on_changes_nothing(d: Dispatcher) -> None:
    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    a, b = _offer("cell-a"), _offer("cell-b")
    _ask(d, a)
    d.clock.advance(0.6)
    d.tick({})
    assert _ask(d, b).trial.seed == 100
    _ask(d, a, finished="eval-0-100", episode_id="ep-late")  # a was only cut off
    assert d.trials["eval-0-100"].cell == "cell-b" and d.stats["late"] == 1
    d.tick({"eval-0-100": "cell-a"})  # a's copy committed first: it is the trial's episode
    assert d.trials["eval-0-100"].state == "done"
    assert d.placement() == {"cell-a": {"trials": 1, "host": "", "cpu": ""}}


@pytest.mark.parametrize("key", ["autoil/t/recipe/lease/cell-b", "autoil/t/recipe/lease/*"])
def test_a_request_for_another_cells_key_or_a_wildcard_is_refused(d: Dispatcher, key: str) -> None:
    from bus.errors import MessageError

    d.open_stage("eval-0", _trials(1), lambda _o, _t: "")
    with pytest.raises(MessageError):
        d._on_request(key, LeaseRequest(offer=_offer("cell-a")))
    assert d.trials["eval-0-100"].state == "pending" and not d.cells


def test_status_names_a_cells_trial_and_the_stages_progress() -> None:
    from autoil.commands.status import doing, render
    from bus.liveness import Member

    def member(role: str, info: dict) -> Member:
        return Member(role, f"{role}-0", True, "running", 0.1, info)

    cell = member("actor", {"instance": "1-a", "trial": "eval-1-100003"})
    recipe = member("recipe", {"stage": "eval-1", "progress": "12/50"})
    assert doing(cell) == "trial eval-1-100003"
    assert doing(recipe) == "stage eval-1 12/50 trials"
    assert "trial eval-1-100003" in render([cell, recipe])


def test_rows_count_each_trial_once() -> None:
    from episodes.trials import split_duplicates

    rows = [
        SimpleNamespace(trial="eval-0-1", n=1),
        SimpleNamespace(trial="", n=2),
        SimpleNamespace(trial="eval-0-1", n=3),
        SimpleNamespace(trial="", n=4),
    ]
    kept, dups = split_duplicates(rows)
    assert [r.n for r in kept] == [1, 2, 4] and [r.n for r in dups] == [3]
