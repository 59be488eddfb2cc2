"""``autoil actor``: one process per cell — run a policy, record episodes, stream them to the store.

    autoil actor --cell cell-0 --env Lift --policy scripted --episodes 100 --connect tcp/H:7447

The loop per episode: reset (a seeded draw from the env's own initial-state distribution) ->
get_obs -> policy -> exec_actions, with action chunking (the policy predicts T actions, Ta are
executed) -> record -> stream chunks through the disk spool to the store. The control loop never
waits for the bus or the disk: chunks go through a bounded pipe to the spool, a deliverer thread
sends them, the heartbeat thread reports the loop's progress, cell status is published best effort.

Config: the ``[actor]`` table of a TOML file (see :class:`ActorConfig`), then command-line flags.
SIGINT/SIGTERM finish the running episode, wait ``--deliver-timeout`` seconds for the store, and
exit; whatever is not yet acknowledged stays in the spool and is sent on the next start.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from actors.announcements import LEDGER_NAME, AnnouncementLedger
from actors.checkpoints import CheckpointFollower
from actors.collect import Collector, CollectorIdentity
from actors.demonstrators import DemoConfig
from actors.policies import ScriptedPolicy
from actors.recorder import EpisodeRecorder
from actors.reset_exec import (
    PRIMITIVES,
    PlanInbox,
    ResetExecConfig,
    ResetExecutor,
)
from actors.runner import SUCCESS_RULES, EpisodeLimits
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig, check_task
from actors.sim.variants import parse_variant
from actors.sinks import EXITS, StoreDelivery, default_spool_dir
from bus import config as cfglib
from bus.errors import ConfigError
from bus.flags import add_bus_flags, resolve
from bus.keys import check_id
from bus.liveness import Heartbeat
from bus.messages import CellStatus
from bus.runner import run_command
from bus.signing import Verifier, require_signing

log = logging.getLogger("autoil.actor")

STARTUP_MAX_S = 300.0
"""Building the simulated cell (model compile, render contexts) without heartbeat ticks: seconds on
a quiet machine; a bound, so a cell stuck starting up is still reported stalled."""
RESET_PLAN_MAX_S = 300.0
"""Running one reset plan (pick-and-place, retrieve, trajectory replay, retries included)."""


@dataclass(frozen=True)
class ActorConfig:
    """One cell's actor."""

    cell: str = "cell-0"
    """Cell id: liveliness ``alive/actor/{cell}``, recorded in every episode."""
    task: str = "Lift"
    """robosuite env name of the simulated cell."""
    policy: str = "scripted"
    """``scripted`` (demonstrator; episodes are source=human), ``keyboard``/``spacemouse``
    (a person), or ``learned``: follow the checkpoints announced for ``checkpoint_policy`` and
    hot-swap each verified one in between episodes (source=autonomous)."""
    checkpoint_policy: str = "dp"
    """Policy name whose announcements a ``learned`` actor follows."""
    checkpoint_public_key: str = ""
    """The learner's Ed25519 public key (PEM): a ``learned`` actor then accepts only checkpoint
    announcements signed with its private key (pinned versions too); empty: no signature check."""
    allow_unsigned_checkpoints: bool = False
    """On a fleet whose Zenoh config authenticates, a ``learned`` actor without
    ``checkpoint_public_key`` is an error unless this is true (then warned at start)."""
    checkpoint_version: str = ""
    """Pin a ``learned`` actor to this version (fetched from the store; announcements of other
    versions ignored); empty: follow the newest announcement."""
    checkpoint_max_future_s: float = 300.0
    """Clock skew allowed for a checkpoint announcement: one dated more than this many seconds
    ahead of the actor's clock is refused (a far-future one would otherwise make every later
    one look like a replay). The newest accepted announcement per policy is kept in the spool
    directory (``checkpoint-announcements.json``), so a restarted actor refuses older ones."""
    source: str = ""
    """Recorded source; empty: ``human`` for scripted/teleop policies, else ``autonomous``."""
    quality: float = 0.9
    """Scripted demonstrator quality."""
    episodes: int = 0
    """Episodes to collect; 0 = until stopped."""
    seed: int = 0
    """Episode i starts from the initial state drawn with seed ``seed + i``."""
    horizon: int = 0
    """Max steps per episode; 0: the task's default."""
    torch_threads: int = 1
    """Intra-op threads of a learned policy's inference."""
    cameras: tuple[str, ...] = ()
    image_hw: tuple[int, int] = (84, 84)
    cheap_render: bool = True
    action_space: str = "delta"
    """``delta`` or ``absolute`` pose targets (``actors.sim.action_space``); a learned policy
    must have been trained on episodes of the same space."""
    n_action_steps: int = 8
    """Ta: actions executed per prediction of an action-chunking policy."""
    success_rule: str = "final"
    """How an episode's ``env_success`` is scored (``actors.runner.SUCCESS_RULES``): ``final``
    (success at the last step; the episode stops after 3 successful steps in a row, keeping a few
    frames after success) or ``any`` (success at any step within the horizon, stopping at the
    first: the reference evaluation protocol, which ``autoil run`` uses for evaluation cells)."""
    chunk_steps: int = 50
    """Steps per episode chunk sent to the store."""
    round: int = 0
    run_id: str = "adhoc"
    spool_dir: str = ""
    """Spool directory; empty: the per-cell default (``$AUTOIL_SPOOL_DIR`` or the state dir)."""
    spool_max_bytes: int = 2 * 2**30
    deliver_timeout_s: float = 60.0
    """At shutdown, how long to wait for the store to acknowledge the last episodes."""
    telemetry: bool = False
    """Publish live telemetry on ``telemetry/{cell}/*`` (camera frames, end-effector pose and
    path, actions, outcomes, policy version, spool backlog); best effort, never blocks."""
    telemetry_step_hz: float = 20.0
    """Pose/action telemetry samples per second at most."""
    telemetry_image_hz: float = 5.0
    """Camera telemetry samples per second at most."""
    join: bool = False
    """Join the running recipe on the bus (``autoil run`` with ``[recipe] cells = "fleet"``) and
    run the trials its conductor leases this cell (``actors.join``): the policy, seed, source,
    round and checkpoint version come with each trial; ``policy`` and ``seed`` are not used."""
    follow_resets: bool = False
    """Start every episode only after running the reset plan the reset service sent for this
    cell (``autoil reset``), from the state it verified; no plan, no episode."""
    reset_fail_prob: float = 0.0
    """Simulation: injected failure probability of every reset primitive but ``operator``."""
    reset_fail_probs: Mapping[str, float] = field(default_factory=dict)
    """Per-primitive injected failure probabilities (override ``reset_fail_prob``)."""
    reset_trajectory: str = ""
    """Recorded trajectory (``.npy`` actions or an episode ``.mcap``) that ``replay_trajectory``
    plays, e.g. "take the object off the hook"; empty: release the gripper and retract."""

    variant: str = ""
    """Collect from an out-of-distribution variant (``actors.sim.variants``, e.g.
    ``"object_mass_scale=3"``, ``"object_xy_scale=2"``); recorded as ``meta.extra["variant"]``.
    A cell that follows resets gets positions from the reset service (``[reset] variant_scale``),
    so only ``object_mass_scale`` is allowed with ``follow_resets``."""
    collection: str = ""
    """A label of what this collection is for (``meta.extra["collection"]``,
    ``EpisodeRow.collection``): the recipe marks out-of-distribution evaluation and
    failure-guided episodes with it; empty: an ordinary collection."""

    def __post_init__(self) -> None:
        try:
            variant = parse_variant(self.variant)
        except ValueError as exc:
            raise ConfigError(f"actor.variant: {exc}") from None
        if self.follow_resets and "object_xy_scale" in variant:
            raise ConfigError(
                "actor.variant object_xy_scale with follow_resets: a cell that "
                "follows resets starts where the reset service's plan says; set [reset] "
                "variant_scale and variant_fraction instead"
            )
        if self.collection:
            check_id(self.collection, "actor.collection")
        if self.success_rule not in SUCCESS_RULES:
            raise ConfigError(
                f"actor.success_rule must be one of {SUCCESS_RULES}, got {self.success_rule!r}"
            )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil actor", description=__doc__.split("\n\n")[0])
    p.add_argument("--cell", help="cell id")
    p.add_argument("--env", dest="task", help="robosuite task")
    p.add_argument("--policy", choices=("scripted", "keyboard", "spacemouse", "learned"))
    p.add_argument(
        "--checkpoint-policy",
        dest="checkpoint_policy",
        help="policy name to follow (with --policy learned)",
    )
    p.add_argument(
        "--checkpoint-version",
        dest="checkpoint_version",
        help="pin that checkpoint version (with --policy learned)",
    )
    p.add_argument(
        "--join",
        action="store_true",
        default=None,
        help="run the trials of the recipe running on the bus (autoil run, [recipe] cells = "
        '"fleet"), until stopped',
    )
    p.add_argument("--episodes", type=int, help="episodes to collect (0: until stopped)")
    p.add_argument("--seed", type=int)
    p.add_argument("--spool", dest="spool_dir", help="spool directory")
    p.add_argument("--deliver-timeout", dest="deliver_timeout_s", type=float)
    p.add_argument(
        "--telemetry", action="store_true", help="publish live telemetry (autoil viewer)"
    )
    p.add_argument(
        "--follow-resets",
        dest="follow_resets",
        action="store_true",
        default=None,
        help="run the reset service's plans before every episode",
    )
    p.add_argument(
        "--reset-fail-prob",
        dest="reset_fail_prob",
        type=float,
        help="simulation: injected failure probability of reset primitives",
    )
    p.add_argument(
        "--reset-trajectory",
        dest="reset_trajectory",
        help="trajectory file (.npy or episode .mcap) replay_trajectory plays",
    )
    add_bus_flags(p)
    return p


def _config(args: argparse.Namespace, data: dict) -> ActorConfig:
    cfg = cfglib.load(ActorConfig, data, "actor")
    flags = {
        k: v
        for k in (
            "cell",
            "task",
            "policy",
            "episodes",
            "seed",
            "spool_dir",
            "deliver_timeout_s",
            "checkpoint_policy",
            "checkpoint_version",
            "follow_resets",
            "reset_fail_prob",
            "reset_trajectory",
            "join",
        )
        if (v := getattr(args, k)) is not None
    }
    cfg = replace(cfg, **flags)
    if args.telemetry:
        cfg = replace(cfg, telemetry=True)
    check_id(cfg.cell, "cell")
    if cfg.episodes < 0:
        raise ConfigError(f"--episodes must be >= 0 (0: until stopped), got {cfg.episodes}")
    check_task(cfg.task)  # before the spool is made
    if cfg.join and cfg.follow_resets:
        raise ConfigError(
            "--join and --follow-resets: a joined cell starts each trial from the trial's "
            "seeded draw; run it without --follow-resets"
        )
    if cfg.join and cfg.policy in ("keyboard", "spacemouse"):
        raise ConfigError("--join runs scripted and learned trials; a teleop cell cannot join yet")
    return cfg


def _make_policy(cfg: ActorConfig, cell: RobosuiteCell) -> object:
    if cfg.policy == "scripted":
        demo = DemoConfig(quality=cfg.quality, seed=cfg.seed, control_hz=cell.control_hz)
        return ScriptedPolicy(cfg.task, demo, cell.privileged, cell.from_delta)
    from actors.teleop import TeleopPolicy, open_device

    return TeleopPolicy(open_device(cfg.policy, cell.env), cell.env)


def run(cfg: ActorConfig, store: StoreDelivery, stop: threading.Event, cfg_hash: str) -> int:
    """Collect until ``cfg.episodes`` are done or ``stop`` is set; returns episodes collected."""
    bus = store.bus
    if cfg.policy == "learned" or cfg.join:  # before the simulator is built: fail fast
        require_signing(
            bus.authenticated,
            bool(cfg.checkpoint_public_key),
            cfg.allow_unsigned_checkpoints,
            "a learned actor needs actor.checkpoint_public_key (the learner's public key)",
            "actor.allow_unsigned_checkpoints",
            log,
        )
    if cfg.join:  # a clash of cell ids is refused before the simulator is built
        from actors.join import say_hello

        say_hello(bus, cfg)
    hb = Heartbeat(bus, state="starting")
    send_status = bus.publisher(bus.keys.cell_status(cfg.cell), best_effort=True)
    with hb.busy("starting", STARTUP_MAX_S):
        variant = parse_variant(cfg.variant)
        cell = RobosuiteCell(
            SimCellConfig(
                task=cfg.task,
                cameras=cfg.cameras,
                camera_hw=cfg.image_hw,
                cheap_render=cfg.cheap_render,
                seed=cfg.seed,
                horizon=_cell_horizon(cfg),
                action_space=cfg.action_space,
                object_mass_scale=variant.get("object_mass_scale", 1.0),
            )
        )
    collector = None
    try:
        follower = None
        if cfg.join:
            policy = None
        elif cfg.policy == "learned":
            import torch  # one intra-op thread: cells share cores, and spinning OpenMP threads

            torch.set_num_threads(max(1, cfg.torch_threads))  # of several cells starve each other
            verifier = (
                Verifier.from_file(cfg.checkpoint_public_key)
                if (cfg.checkpoint_public_key)
                else None
            )
            follower = CheckpointFollower(
                bus,
                cfg.checkpoint_policy,
                cell.obs_spec,
                cell.action_dim,
                pinned=cfg.checkpoint_version or None,
                verifier=verifier,
                action_space=cell.action_space,
                ledger=AnnouncementLedger(Path(store.spool.root) / LEDGER_NAME),
                max_future_s=cfg.checkpoint_max_future_s,
            )
            follower.start()
            policy = None
        else:
            policy = _make_policy(cfg, cell)
        source = cfg.source or ("autonomous" if cfg.policy == "learned" else "human")
        identity = CollectorIdentity(
            cfg.cell,
            source,
            cfg.run_id,
            cfg.round,
            cfg_hash,
            collection=cfg.collection,
            variant=cfg.variant,
        )
        recorder = EpisodeRecorder(store.pipe, cfg.chunk_steps)
        limits = EpisodeLimits(
            max_steps=cell.horizon, n_action_steps=cfg.n_action_steps, success_rule=cfg.success_rule
        )
        tel = _telemetry(cfg, store) if cfg.telemetry else None
        collector = Collector(
            cell,
            policy,
            recorder,
            identity,
            limits,
            on_step=hb.tick,
            telemetry=tel,
            busy=hb.busy,
            object_xy_scale=variant.get("object_xy_scale", 1.0),
        )
        if cfg.join:
            from actors.join import run_trials

            verifier = (
                Verifier.from_file(cfg.checkpoint_public_key) if cfg.checkpoint_public_key else None
            )
            return run_trials(cfg, bus, cell, collector, hb, stop, verifier, cfg_hash)
        if cfg.follow_resets:
            return _follow_resets(cfg, bus, cell, collector, hb, stop, follower)
        done = 0
        while not stop.is_set() and (cfg.episodes == 0 or done < cfg.episodes):
            if follower is not None and not _swap(collector, follower, hb, stop, cfg):
                break
            send_status(CellStatus(cell=cfg.cell, state="running", t_unix_ns=time.time_ns()))
            hb.tick("running")
            summary = collector.run_one(seed=cfg.seed + done)
            done += 1
            hb.tick("ready", episodes=str(done), last=summary.episode_id)
            send_status(
                CellStatus(
                    cell=cfg.cell,
                    state="ready",
                    episode_id=summary.episode_id,
                    t_unix_ns=time.time_ns(),
                )
            )
            print(
                f"{cfg.cell}: episode {done} {summary.episode_id} success={summary.env_success} "
                f"steps={summary.n_steps}",
                flush=True,
            )
        return done
    finally:
        if follower is not None:
            follower.stop()
        if collector is not None and collector.telemetry is not None:
            collector.telemetry.close()
        hb.stop()
        cell.close()


def _cell_horizon(cfg: ActorConfig) -> int | None:
    """The simulator's horizon: ``cfg.horizon`` (None: the task's default); a joined cell's is
    at least ``actors.join.JOIN_HORIZON`` (each trial says how many steps it runs)."""
    if cfg.join:
        from actors.join import JOIN_HORIZON

        return max(cfg.horizon, JOIN_HORIZON)
    return cfg.horizon or None


def _telemetry(cfg: ActorConfig, store: StoreDelivery) -> object:
    from telemetry.actor import ActorTelemetryConfig, actor_telemetry

    tel = actor_telemetry(
        store.bus,
        cfg.cell,
        cfg.cameras,
        ActorTelemetryConfig(step_hz=cfg.telemetry_step_hz, image_hz=cfg.telemetry_image_hz),
    )
    tel.watch_spool(store.deliverer.stats)
    return tel


def _follow_resets(
    cfg: ActorConfig,
    bus: object,
    cell: RobosuiteCell,
    collector: Collector,
    hb: Heartbeat,
    stop: threading.Event,
    follower: CheckpointFollower | None,
) -> int:
    """The loop of a cell that follows reset plans: wait for a plan (reporting ``ready``), run and
    verify it, answer ``ResetResult``, and only after a verified reset run one episode from the
    verified state; then report ``awaiting_tag``. Returns episodes collected."""
    probs = {p: cfg.reset_fail_prob for p in PRIMITIVES if p != "operator"}
    executor = ResetExecutor(
        cell,
        cfg.cell,
        ResetExecConfig(
            fail_probs={**probs, **cfg.reset_fail_probs},
            seed=cfg.seed,
            trajectories={cfg.task: cfg.reset_trajectory} if cfg.reset_trajectory else {},
        ),
    )
    inbox = PlanInbox(bus, cfg.cell)
    send_status = bus.publisher(bus.keys.cell_status(cfg.cell))  # reliable: it sequences resets

    def status(state, ep=None):
        return send_status(
            CellStatus(cell=cfg.cell, state=state, episode_id=ep, t_unix_ns=time.time_ns())
        )

    done, last = 0, None
    try:
        while not stop.is_set() and (cfg.episodes == 0 or done < cfg.episodes):
            plan = inbox.wait(stop, lambda: (hb.tick("waiting_for_plan"), status("ready", last)))  # noqa: B023
            if plan is None:
                break
            status("resetting")
            with hb.busy("resetting", RESET_PLAN_MAX_S):
                outcome = executor.run(plan)
            bus.put(bus.keys.reset_result(cfg.cell), outcome.result)
            print(
                f"{cfg.cell}: reset {plan.plan_id} {plan.primitive} -> {plan.target_id}: "
                f"ok={outcome.result.ok} verified={outcome.result.verified} "
                f"{outcome.result.reason}",
                flush=True,
            )
            if outcome.state is None:
                continue
            if follower is not None and not _swap(collector, follower, hb, stop, cfg):
                break
            status("running")
            hb.tick("running")
            summary = collector.run_one(
                initial_state=outcome.state,
                extra={"reset_target": plan.target_id, "reset_plan": plan.plan_id},
            )
            done, last = done + 1, summary.episode_id
            status("awaiting_tag", last)
            hb.tick("awaiting_tag", episodes=str(done), last=last)
            print(
                f"{cfg.cell}: episode {done} {last} success={summary.env_success} "
                f"steps={summary.n_steps} target={plan.target_id}",
                flush=True,
            )
    finally:
        executor.close()
    return done


def _swap(
    collector: Collector,
    follower: CheckpointFollower,
    hb: Heartbeat,
    stop: threading.Event,
    cfg: ActorConfig,
) -> bool:
    """Between episodes: take the newest verified checkpoint (waiting for the first one).
    Returns False when stopped while waiting."""
    waited = 0.0
    while (latest := follower.latest()) is None:
        if follower.refused:  # the pinned version: waiting cannot fix it
            raise ConfigError(f"{cfg.cell} cannot run the pinned checkpoint {follower.refused}")
        hb.tick("waiting_for_checkpoint")
        if waited % 10 == 0:
            print(
                f"{cfg.cell}: waiting for a checkpoint of {cfg.checkpoint_policy!r}"
                f"{' (' + follower.last_error + ')' if follower.last_error else ''}",
                flush=True,
            )
        if stop.wait(0.5):
            return False
        waited += 0.5
    version, policy = latest
    if collector.policy is not policy:
        old = getattr(collector.policy, "version", None)
        spec = policy.spec
        collector.policy = policy
        collector.limits = replace(
            collector.limits, n_obs_steps=spec.n_obs_steps, n_action_steps=spec.n_action_steps
        )
        print(f"{cfg.cell}: swapped policy {old} -> {version}", flush=True)
    return True


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("actor", args.verbose, lambda stop: _collect(args, stop), exits=EXITS)


def _collect(args: argparse.Namespace, stop: threading.Event) -> int:
    resolved = resolve(args)
    cfg = _config(args, resolved.data)
    spool = cfg.spool_dir or str(default_spool_dir(cfg.cell))
    with StoreDelivery(resolved.bus, cfg.cell, spool, cfg.spool_max_bytes) as store:
        n = run(cfg, store, stop, cfglib.config_hash(cfg))
        delivered = store.wait_delivered(cfg.deliver_timeout_s)
    print(
        f"autoil actor: {n} episodes collected, "
        f"{'all delivered' if delivered else 'some still spooled'}",
        flush=True,
    )
    return 0 if delivered else 3
