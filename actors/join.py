"""A cell that joins a running recipe (``autoil actor --join``): ask its conductor for a trial,
run it, say it is done, ask again.

    autoil actor --join --cell cell-7 --env Lift --config configs/lift_smoke.toml \\
        --connect tcp/ROUTER:7447

The cell advertises what it can run (:class:`bus.messages.CellOffer`: task, action space,
observation keys, cameras, variant, scripted demonstrator and learned policies, host and CPU);
the conductor of ``autoil run`` with ``[recipe] cells = "fleet"`` leases it one trial at a time
(:class:`bus.messages.Trial`). A trial is a function of its seed: the initial state is drawn with
it and the policy's noise is seeded with it, so which cell runs a trial does not change its
outcome (on one CPU kind). A learned trial names its checkpoint version; the cell fetches and
verifies exactly that version (the hot-swap path) and never runs another. While it runs, the
cell's heartbeat names the trial, which keeps the lease; between recipes, or between stages, the
cell waits. Every episode goes through the spool to the store as any other.
"""

from __future__ import annotations

import logging
import os
import platform
import secrets
import threading
import time
from dataclasses import replace
from typing import Any

from actors.checkpoints import CheckpointFollower
from actors.collect import Collector, CollectorIdentity
from actors.runner import EpisodeLimits
from bus.errors import BusError, ConfigError
from bus.messages import CellOffer, LeaseReply, LeaseRequest, Trial
from bus.queries import RemoteError

log = logging.getLogger("autoil.actor.join")

JOIN_HORIZON = 1000
"""Steps a joined cell can run per episode at least (its simulator's horizon): evaluation
trials of the reference protocol run 400."""
FETCH_MAX_S = 600.0
"""Longest a joined cell waits for a trial's checkpoint before it gives the trial back."""
POLICY_CACHE = 2
"""Loaded checkpoints a joined cell keeps (the stage's, and the previous stage's)."""


def cpu_model() -> str:
    """The host's CPU model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()[:200]
    except OSError:
        pass
    return (platform.processor() or platform.machine())[:200]


INSTANCE = f"{os.getpid()}-{secrets.token_hex(4)}"
"""This process's instance id: two processes under one cell id are told apart by it."""


def say_hello(bus: Any, cfg: Any) -> None:
    """Before the simulator is built (seconds): a recipe running on the bus refuses a second
    process under a cell id in use now, not after the build (ConfigError); no recipe yet is
    fine (the cell waits for one once it is built)."""
    offer = CellOffer(
        cell=cfg.cell,
        instance=INSTANCE,
        task=cfg.task,
        action_space=cfg.action_space,
        policies=(),
        host=platform.node()[:200],
        cpu=cpu_model(),
    )
    try:
        reply = bus.query(
            bus.keys.recipe_lease(cfg.cell),
            LeaseRequest(offer=offer, hello=True),
            LeaseReply,
            timeout_s=3.0,
        )
    except BusError:
        return
    if reply.refused:
        raise ConfigError(f"{cfg.cell}: the recipe refused this cell: {reply.reason}")


def make_offer(cfg: Any, cell: Any) -> CellOffer:
    """What this cell can run, from its config and its built simulator."""
    return CellOffer(
        cell=cfg.cell,
        instance=INSTANCE,
        task=cfg.task,
        action_space=cell.action_space,
        obs_keys=tuple(sorted(cell.obs_spec)),
        cameras=tuple(cfg.cameras),
        image_hw=tuple(cfg.image_hw),
        horizon=cell.horizon,
        variant=cfg.variant,
        host=platform.node()[:200],
        cpu=cpu_model(),
    )


class _Policies:
    """The policies of the trials: the scripted demonstrator (per quality) and pinned
    checkpoints, fetched through the store and verified, a few kept loaded."""

    def __init__(self, cfg: Any, bus: Any, cell: Any, verifier: Any):
        self.cfg, self.bus, self.cell, self.verifier = cfg, bus, cell, verifier
        self.loaded: dict[tuple[str, str], Any] = {}

    def get(self, t: Trial, tick: Any, stop: threading.Event) -> tuple[Any, str]:
        """(the trial's policy, "") or (None, why this cell cannot run it); (None, "") when
        stopped meanwhile."""
        if t.policy == "scripted":
            from actors.demonstrators import DemoConfig
            from actors.policies import ScriptedPolicy

            key = ("scripted", f"{t.quality:g}")
            if key not in self.loaded:
                demo = DemoConfig(quality=t.quality, seed=t.seed, control_hz=self.cell.control_hz)
                self.loaded[key] = ScriptedPolicy(
                    self.cfg.task, demo, self.cell.privileged, self.cell.from_delta
                )
            return self.loaded[key], ""
        key = (t.checkpoint_policy, t.version)
        if key in self.loaded:
            return self.loaded[key], ""
        follower = CheckpointFollower(
            self.bus,
            t.checkpoint_policy,
            self.cell.obs_spec,
            self.cell.action_dim,
            pinned=t.version,
            verifier=self.verifier,
            action_space=self.cell.action_space,
        )
        follower.start()
        try:
            deadline = time.monotonic() + FETCH_MAX_S
            while (latest := follower.latest()) is None:
                if follower.refused:
                    return None, f"cannot run {t.checkpoint_policy}.{t.version}: {follower.refused}"
                if time.monotonic() > deadline:
                    return None, (
                        f"no {t.checkpoint_policy}.{t.version} after {FETCH_MAX_S:.0f} s "
                        f"({follower.last_error or 'not in the store'})"
                    )
                tick("fetching_checkpoint")
                if stop.wait(0.2):
                    return None, ""
        finally:
            follower.stop()
        checkpoints = [k for k in self.loaded if k[0] != "scripted"]
        for old in checkpoints[: max(0, len(checkpoints) - POLICY_CACHE + 1)]:
            del self.loaded[old]  # the oldest first
        self.loaded[key] = latest[1]
        return latest[1], ""


def run_trials(
    cfg: Any,
    bus: Any,
    cell: Any,
    collector: Collector,
    hb: Any,
    stop: threading.Event,
    verifier: Any,
    cfg_hash: str,
) -> int:
    """Ask for trials and run them until stopped (or ``cfg.episodes`` are done); returns
    episodes collected. ConfigError when the recipe refuses this cell (its id in use)."""
    offer = make_offer(cfg, cell)
    hb.tick("waiting_for_trial", instance=offer.instance)  # whose heartbeat renews the lease
    policies = _Policies(cfg, bus, cell, verifier)
    done = 0
    finished, episode, failed = "", "", ""
    said, said_at = "", 0.0

    def note(text: str) -> None:  # what the cell waits for, on change or every 30 s
        nonlocal said, said_at
        if text != said or time.monotonic() - said_at > 30:
            said, said_at = text, time.monotonic()
            print(f"{cfg.cell}: {text}", flush=True)

    print(
        f"{cfg.cell}: joining the recipe on the bus as {offer.instance} ({offer.task}, "
        f"{offer.action_space} actions, {len(offer.obs_keys)} observation keys"
        f"{', cameras ' + ','.join(offer.cameras) if offer.cameras else ''}; {offer.cpu})",
        flush=True,
    )
    while not stop.is_set() and (cfg.episodes == 0 or done < cfg.episodes):
        hb.tick("waiting_for_trial")
        request = LeaseRequest(offer=offer, finished=finished, episode_id=episode, failed=failed)
        try:
            reply = bus.query(bus.keys.recipe_lease(cfg.cell), request, LeaseReply, timeout_s=5.0)
        except RemoteError as exc:
            note(f"the recipe answered an error: {exc}")
            stop.wait(2.0)
            continue
        except BusError:
            key = bus.keys.recipe_lease(cfg.cell)
            note(f"no recipe on the bus yet (nothing answers {key}); waiting")
            stop.wait(1.0)
            continue
        finished, episode, failed = "", "", ""  # the conductor has it
        if reply.refused:
            raise ConfigError(f"{cfg.cell}: the recipe refused this cell: {reply.reason}")
        if reply.trial is None:
            note(f"no trial for this cell: {reply.reason or 'none now'}")
            stop.wait(reply.wait_s)
            continue
        t = reply.trial
        hb.tick("running", trial=t.trial_id)
        print(f"{cfg.cell}: running trial {t.trial_id} (seed {t.seed})", flush=True)
        policy, why = policies.get(t, lambda s, tid=t.trial_id: hb.tick(s, trial=tid), stop)
        if policy is None:
            if not why:
                break  # stopped
            print(f"{cfg.cell}: gives trial {t.trial_id} back: {why}", flush=True)
            finished, failed = t.trial_id, why
            hb.tick("ready", trial="")
            continue
        _configure(collector, cfg, t, policy, cfg_hash)
        summary = collector.run_one(seed=t.seed, extra={"trial": t.trial_id, "stage": t.stage})
        done += 1
        finished, episode = t.trial_id, summary.episode_id
        hb.tick("ready", trial="", episodes=str(done), last=episode)
        print(
            f"{cfg.cell}: trial {t.trial_id} {episode} success={summary.env_success} "
            f"steps={summary.n_steps}",
            flush=True,
        )
    if finished:  # say the last one is done (best effort: its commit says so too)
        try:
            bus.query(
                bus.keys.recipe_lease(cfg.cell),
                LeaseRequest(offer=offer, finished=finished, episode_id=episode, failed=failed),
                LeaseReply,
                timeout_s=2.0,
            )
        except BusError:
            pass
    return done


def _configure(collector: Collector, cfg: Any, t: Trial, policy: Any, cfg_hash: str) -> None:
    """The collector as the trial asks: its policy, identity (source, round, run, collection,
    variant) and limits (horizon, success rule, the policy's chunking)."""
    collector.policy = policy
    collector.identity = CollectorIdentity(
        cfg.cell,
        t.source,
        t.run_id,
        t.round,
        cfg_hash,
        collection=t.collection,
        variant=t.variant,
    )
    limits = EpisodeLimits(
        max_steps=t.horizon or collector.cell.horizon,
        n_action_steps=t.n_action_steps or cfg.n_action_steps,
        success_rule=t.success_rule or cfg.success_rule,
    )
    spec = getattr(policy, "spec", None)
    if spec is not None:  # a learned policy chunks as it was trained
        limits = replace(limits, n_obs_steps=spec.n_obs_steps, n_action_steps=spec.n_action_steps)
    collector.limits = limits
