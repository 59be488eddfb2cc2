"""The recipe's trial leases: cells that join a running recipe ask its conductor for work.

A rollout stage of ``autoil run`` with ``[recipe] cells = "fleet"`` is a set of :class:`Trial`
messages keyed by seed. A joined cell (``autoil actor --join``) sends a :class:`LeaseRequest`
(what it can run, :class:`CellOffer`, and the trial it has just finished) to
``Keys.recipe_lease()``; the conductor answers a :class:`LeaseReply` holding the next trial it
may run, or none and why. The lease lasts while the cell's heartbeat names the trial
(``info["trial"]``); a cell that dies, is cut off or stalls loses it and the trial runs elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from bus import checks
from bus.errors import ValidationError
from bus.keys import check_id

TrialPolicy = Literal["scripted", "learned"]
TRIAL_POLICIES: tuple[str, ...] = ("scripted", "learned")


def _text(value: str, what: str, max_len: int = 256) -> None:
    if not isinstance(value, str) or len(value) > max_len:
        raise ValidationError(f"{what} must be a string of at most {max_len} characters")


@dataclass(frozen=True)
class CellOffer:
    """What one cell can run: the conductor leases it only trials it can do, and says by name
    why a cell gets none."""

    TYPE: ClassVar[str] = "CellOffer"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    cell: str
    instance: str
    """Random per actor process start: two processes under one cell id are told apart."""
    task: str
    action_space: str
    obs_keys: tuple[str, ...] = ()
    """Observation keys the cell produces (a learned trial's policy must need only these)."""
    cameras: tuple[str, ...] = ()
    image_hw: tuple[int, int] = (84, 84)
    horizon: int = 0
    """Steps the cell can run per episode at most."""
    variant: str = ""
    """The out-of-distribution variant the cell was built with (``actors.sim.variants``)."""
    policies: tuple[str, ...] = TRIAL_POLICIES
    """Which trial policies it runs: ``scripted`` (its demonstrator), ``learned``."""
    host: str = ""
    cpu: str = ""
    """The host's CPU model: per-trial outcomes reproduce bitwise on one CPU kind only."""

    def __post_init__(self) -> None:
        check_id(self.cell, "cell")
        check_id(self.instance, "instance")
        check_id(self.task, "task")
        check_id(self.action_space, "action_space")
        checks.ids(self.obs_keys, "obs_keys")
        checks.ids(self.cameras, "cameras")
        if len(self.image_hw) != 2 or not all(1 <= int(x) <= 4096 for x in self.image_hw):
            raise ValidationError("image_hw must be two sizes in [1, 4096]")
        checks.non_negative_int(self.horizon, "horizon")
        for p in self.policies:
            checks.one_of(p, TRIAL_POLICIES, "policies")
        _text(self.variant, "variant")
        _text(self.host, "host")
        _text(self.cpu, "cpu")


@dataclass(frozen=True)
class LeaseRequest:
    """A cell asks for its next trial; ``finished``: the trial it has just run (its episode is
    in the cell's spool, on its way to the store)."""

    TYPE: ClassVar[str] = "LeaseRequest"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    offer: CellOffer
    finished: str = ""
    episode_id: str = ""
    hello: bool = False
    """Only check that the cell may join (its id not in use by another running process): sent
    before the cell builds its simulator, so a clash is refused at once; no trial is leased."""
    failed: str = ""
    """Why the cell could not run ``finished`` (e.g. its checkpoint does not fit the cell): the
    trial goes back to the queue and the cell gets no more of its kind."""

    def __post_init__(self) -> None:
        _text(self.failed, "failed", 2000)
        if self.finished:
            check_id(self.finished, "finished")
        if self.episode_id:
            check_id(self.episode_id, "episode_id")


@dataclass(frozen=True)
class Trial:
    """One rollout of a stage, a function of its seed: the initial state is drawn with ``seed``
    and the policy's sampling noise is seeded with it, whichever cell runs it."""

    TYPE: ClassVar[str] = "Trial"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    trial_id: str
    """``<stage>-<seed>``: recorded in the episode (``meta.extra["trial"]``, ``EpisodeRow.trial``);
    the first committed episode of a trial counts, later copies are duplicates."""
    run_id: str
    stage: str
    seed: int
    policy: TrialPolicy
    source: str
    round: int = 0
    checkpoint_policy: str = ""
    version: str = ""
    """A learned trial runs exactly this checkpoint version (never another)."""
    collection: str = ""
    horizon: int = 0
    """Steps at most; 0: the cell's default."""
    success_rule: str = ""
    """Empty: the cell's default."""
    n_action_steps: int = 0
    """Ta of the scripted demonstrator (a learned policy chunks as it was trained); 0: the
    cell's."""
    variant: str = ""
    quality: float = 0.9
    """Scripted demonstrator quality."""
    lease_s: float = 60.0
    """The lease lasts this long past the cell's last heartbeat naming the trial."""

    def __post_init__(self) -> None:
        check_id(self.trial_id, "trial_id")
        check_id(self.run_id, "run_id")
        check_id(self.stage, "stage")
        checks.non_negative_int(self.seed, "seed")
        checks.one_of(self.policy, TRIAL_POLICIES, "policy")
        check_id(self.source, "source")
        checks.non_negative_int(self.round, "round")
        for value, what in (
            (self.checkpoint_policy, "checkpoint_policy"),
            (self.version, "version"),
        ):
            if value:
                check_id(value, what)
        if self.policy == "learned" and not (self.checkpoint_policy and self.version):
            raise ValidationError("a learned trial names its checkpoint_policy and version")
        if self.collection:
            check_id(self.collection, "collection")
        checks.non_negative_int(self.horizon, "horizon")
        checks.non_negative_int(self.n_action_steps, "n_action_steps")
        _text(self.success_rule, "success_rule", 16)
        _text(self.variant, "variant")
        checks.finite_float(self.quality, "quality", 0.0, 1.0)
        checks.finite_float(self.lease_s, "lease_s", 0.1, 86_400.0)


@dataclass(frozen=True)
class LeaseReply:
    """The conductor's answer: a trial, or none (ask again in ``wait_s``) and why; ``refused``:
    this cell cannot join at all (e.g. its id is in use by another running process)."""

    TYPE: ClassVar[str] = "LeaseReply"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 2**10
    trial: Trial | None = None
    wait_s: float = 1.0
    reason: str = ""
    refused: bool = False

    def __post_init__(self) -> None:
        checks.finite_float(self.wait_s, "wait_s", 0.0, 3600.0)
        _text(self.reason, "reason", 2000)
