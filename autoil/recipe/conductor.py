"""The :class:`Conductor`: services, cells and reset services of one run directory, and the
loop over its stages (:mod:`autoil.recipe.stages`)."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from autoil.recipe import stages as stages_mod
from autoil.recipe import strategies
from autoil.recipe.config import (
    RecipeConfig,
    RecipeError,
    RunState,
    check_algorithm_b,
)
from autoil.recipe.keys import copy_run, fork, snapshots_owed, stage_keys
from autoil.recipe.procs import Procs, say
from bus import config as cfglib
from bus.config import BusConfig, free_port
from bus.errors import BusError, ConfigError


class Conductor:
    """Runs the stages of one run directory."""

    def __init__(
        self,
        config_path: Path,
        out: Path,
        *,
        resume: bool = False,
        connect: tuple[str, ...] = (),
        telemetry: bool = False,
        bus_args: tuple[str, ...] = (),
        secrets: Path | None = None,
        public_key: Path | None = None,
        fork_from: Path | None = None,
        snapshots: dict[str, Path] | None = None,
        cells: str | None = None,
    ):
        """``fork_from``: start a new run as a copy of that snapshot of another run's first
        stages (:func:`autoil.recipe.keys.fork`); ``snapshots``: {stage: DIR}, leave a snapshot
        of this run in DIR right after that stage (``autoil experiment`` shares it); ``cells``:
        overrides ``[recipe] cells`` (``autoil run --cells``)."""
        # absolute: the children run in the repository, not in the caller's directory
        self.config_path, self.out = Path(config_path).resolve(), Path(out).resolve()
        self.data = cfglib.read_toml(str(self.config_path))
        if cells is not None:
            self.data.setdefault("recipe", {})["cells"] = cells
        self.recipe = cfglib.load(RecipeConfig, self.data, "recipe")
        from learner.train import load_experiment
        from learner.variants import experiment_tables

        self.experiment = load_experiment(experiment_tables(self.data))
        self.policy = self.experiment.policy.name
        self.experiment_b = None
        """Algorithm B (``[policy_b]``), trained by a second learner for rounds >= 1; None: A."""
        if "policy_b" in self.data or "train_b" in self.data:
            self.experiment_b = load_experiment(experiment_tables(self.data, "b"))
            check_algorithm_b(self.recipe, self.experiment, self.experiment_b)
        if self.recipe.novelty:  # the [novelty] table, checked before anything runs
            from learner.novelty import NoveltyConfig

            cfglib.load(NoveltyConfig, self.data, "novelty")
        from actors.sim.robosuite_cell import reference_horizon

        self.eval_horizon = self.recipe.eval_horizon or reference_horizon(self.recipe.task)
        """Steps of every evaluation trial (recorded in the evaluation records)."""
        self.human_file = (
            str(Path(self.recipe.human_file).resolve()) if (self.recipe.human_file) else ""
        )
        if self.recipe.human == "robomimic":
            self._check_human_file()
        self.connect, self.telemetry, self.bus_args = connect, telemetry, bus_args
        self.secrets = Path(secrets) if secrets is not None else None
        if self.secrets is not None:
            missing = [
                f"client-{r}.json5"
                for r in ("reset", "operator")
                if not (self.secrets / f"client-{r}.json5").is_file()
            ]
            if self.recipe.cells == "local":  # the cells it starts: cell-0 .. cell-(actors-1)
                missing += [
                    f"client-actor-cell-{k}.json5"
                    for k in range(self.recipe.actors)
                    if not (self.secrets / f"client-actor-cell-{k}.json5").is_file()
                ]
            if missing:
                raise ConfigError(
                    f"--fleet-secrets {self.secrets}: no {', '.join(missing)} (make them with "
                    "broker_cfg/make_fleet_secrets.py; every cell has its own identity: "
                    f"--cells {self.recipe.actors} for this recipe's cells)"
                )
        self.state_path = self.out / "state.json"
        chash = cfglib.config_hash(
            {"recipe": self.recipe, "experiment": self.experiment}
            | ({"b": self.experiment_b} if self.experiment_b else {})
        )
        self.keys = stage_keys(self.data, self.recipe.stages())
        """{stage: key}: what each stage's outputs depend on (autoil.recipe.keys)."""
        self.snapshots = {k: Path(v).resolve() for k, v in (snapshots or {}).items()}
        unknown = sorted(set(self.snapshots) - set(self.keys))
        if unknown:
            raise ConfigError(
                f"--snapshot-after {unknown[0]}: not a stage of this run ({', '.join(self.keys)})"
            )
        if fork_from is not None and not self.state_path.exists():
            brought = fork(Path(fork_from), self.out, self.keys, chash)
            say(f"forked from {fork_from}: {', '.join(brought) or 'no stages'} shared")
            resume = True
        self.out.mkdir(parents=True, exist_ok=True)
        if self.state_path.exists():
            if not resume:
                raise RecipeError(
                    f"{self.out} already holds a run (state.json): pass --resume to "
                    "continue it, or choose another --out"
                )
            self.state = RunState.load(self.state_path)
            if self.state.config_hash != chash:
                raise RecipeError(
                    f"{self.config_path} differs from the config this run started "
                    f"with (hash {self.state.config_hash}, now {chash}); resume "
                    "with the same file, or start a new --out"
                )
        else:
            self.state = RunState(f"{self.recipe.name}-{time.strftime('%Y%m%d-%H%M%S')}", chash)
            self.state.save(self.state_path)
        (self.out / "config.toml").write_text(self.config_path.read_text())
        self.procs = Procs(self.out / "logs")
        self.endpoint = connect[0] if connect else f"tcp/127.0.0.1:{free_port()}"
        self.services: list[str] = []
        self.bus: Any = None
        self.public_key: Path | None = None
        """The cells accept only checkpoints signed by this key's learner: an embedded run's own
        key; with --connect the fleet learner's (``--checkpoint-public-key``, or the one in
        ``--fleet-secrets``)."""
        if connect and public_key is not None:
            if not Path(public_key).is_file():
                raise ConfigError(f"--checkpoint-public-key {public_key}: no such file")
            self.public_key = Path(public_key).resolve()
        elif connect and self.secrets and (self.secrets / "checkpoint-signing.pub").is_file():
            self.public_key = (self.secrets / "checkpoint-signing.pub").resolve()
        self.train_progress: dict[str, float] = {}
        """The newest ``train`` telemetry of the learner (step, loss, samples/s)."""
        self.dispatcher: Any = None
        """``cells = "fleet"``: the trial leases (autoil.recipe.dispatch.Dispatcher)."""
        self.placed: dict[str, Any] = {}
        """``cells = "fleet"``: {rollout stage: which cells ran its trials} of the running stage."""
        self.warnings: list[str] = []
        """Settings this run could not honour as written, recorded in state.json and the report."""
        actor_rule = self.data.get("actor", {}).get("success_rule")
        if actor_rule is not None and actor_rule != self.recipe.success_rule:
            raise ConfigError(
                f"[actor] success_rule = {actor_rule!r} but recipe.success_rule = "
                f"{self.recipe.success_rule!r}: the recipe scores every episode (collection and "
                "evaluation) by recipe.success_rule; set it there"
            )
        if self.recipe.eval_rule != self.recipe.success_rule:
            self.warnings.append(
                f"recipe.eval_success_rule = {self.recipe.eval_rule!r} differs from "
                f"recipe.success_rule = {self.recipe.success_rule!r}: filter F, N_A and the "
                "collection rate count success one way, the evaluation another"
            )
        if self.recipe.cells == "fleet" and self.recipe.resets:
            self.warnings.append(
                "recipe.resets = true with cells = 'fleet': each trial starts from its seeded "
                "draw of rho_0, restored by the cell itself; no reset service plans, verifies "
                "or accounts the resets of a fleet run yet"
            )

    def _check_human_file(self) -> None:
        """The robomimic file's demos act in the action space of the recipe's cells: a policy
        trained on delta actions cannot drive a cell that takes absolute targets (or back)."""
        import h5py

        from actors.actor import ActorConfig
        from autoil.formats.robomimic_import import file_cell_config
        from autoil.formats.robomimic_io import RobomimicFileError

        cells = cfglib.load(ActorConfig, self.data, "actor").action_space
        try:
            with h5py.File(self.human_file, "r") as f:
                if not isinstance(f.get("data"), h5py.Group):
                    raise RobomimicFileError("no 'data' group (not a robomimic dataset)")
                demos = file_cell_config(f["data"], self.recipe.task).action_space
        except (OSError, RobomimicFileError) as exc:
            raise ConfigError(f"recipe.human_file {self.human_file}: {exc}") from exc
        if demos != cells:
            raise ConfigError(
                f"recipe.human_file {self.human_file}: its demos act in {demos} "
                f"actions, the recipe's cells take {cells} ones ([actor] "
                "action_space): a policy trained on them could not drive the "
                "cells. Set [actor] action_space = "
                f'"{demos}", or record the demos in {cells} actions'
            )

    # -- services -------------------------------------------------------------------------------
    def bus_flags(self, role: str = "operator", cell: str = "") -> list[str]:
        """Bus flags of a child of ``role``: its own client config with ``--fleet-secrets`` (a
        cell's: its own identity, ``client-actor-CELL.json5``; there is no shared one)."""
        if self.secrets is not None:
            name = f"client-{role}-{cell}.json5" if cell else f"client-{role}.json5"
            return ["--connect", self.endpoint, "--config", str(self.secrets / name)]
        return ["--connect", self.endpoint, *self.bus_args]

    def start_services(self) -> None:
        cfg = ["--config", str(self.config_path)]
        if not self.connect:
            # checkpoints signed by the run's learner, verified by its cells (Ed25519)
            from bus.signing import KEY_NAME, generate_keypair

            keys = self.out / "keys"
            if not (keys / f"{KEY_NAME}.key").exists() and not self.state.stages:
                generate_keypair(keys)  # a new run (a run started unsigned stays unsigned)
            signed = (keys / f"{KEY_NAME}.key").exists()
            self.public_key = keys / f"{KEY_NAME}.pub" if signed else None
            sign = (
                ["--set", f'learner.signing_key="{keys / (KEY_NAME + ".key")}"'] if signed else []
            )
            # the store keeps only the checkpoints the run's learner signed
            signed_only = (
                ["--set", f'store.checkpoint_public_key="{self.public_key}"'] if signed else []
            )
            self.procs.start(
                "store",
                "store",
                "--root",
                str(self.out / "store"),
                "--listen",
                self.endpoint,
                *cfg,
                *self.bus_args,
                *signed_only,
                wait_for="serving",
            )
            self.procs.start("success", "success", *self.bus_flags(), *cfg, wait_for="tagging")
            self.procs.start(
                "learner",
                "learner",
                *cfg,
                "--work-dir",
                str(self.out / "learner"),
                *sign,
                *self.bus_flags(),
                wait_for="serving",
            )
            self.services = ["store", "success", "learner"]
            if self.experiment_b is not None:  # algorithm B: a learner of its own
                self.procs.start(
                    "learner-b",
                    "learner",
                    *cfg,
                    "--variant",
                    "b",
                    "--id",
                    "learner-b",
                    "--work-dir",
                    str(self.out / "learner-b"),
                    *sign,
                    *self.bus_flags(),
                    wait_for="serving",
                )
                self.services.append("learner-b")
            say(
                f"services up on {self.endpoint} (store {self.out / 'store'}, logs "
                f"{self.procs.logs})"
            )
        if self.telemetry:  # one Rerun recording of the whole run: DIR/telemetry.rrd
            from telemetry.embedded import viewer_args

            fleet = cfglib.load(BusConfig, self.data, "bus").fleet
            self.procs.start(
                "viewer",
                *viewer_args(
                    self.endpoint, fleet, self.state.run_id, save=self.out / "telemetry.rrd"
                ),
                *self.bus_flags()[2:],
                wait_for="recording",
            )
            say(
                f"telemetry: {self.out / 'telemetry.rrd'} (live: autoil viewer --spawn "
                f"--connect {self.endpoint})"
            )
        from bus.messages import OperatorRequest, Telemetry
        from bus.session import Bus

        zcfg = self.bus_args[1] if self.bus_args[:1] == ("--config",) else ""
        if self.secrets is not None:
            zcfg = str(self.secrets / "client-operator.json5")
        bus_cfg = dataclasses.replace(  # the file's [bus] table (e.g. the fleet name) too
            cfglib.load(BusConfig, self.data, "bus"),
            connect=(self.endpoint,),
            mode="client" if self.connect else "peer",
            zenoh_config=zcfg,
        )
        self.bus = Bus(bus_cfg, "recipe", f"recipe-{os.getpid()}")
        self.bus.subscribe(
            self.bus.keys.telemetry_stream_all("train"),
            Telemetry,
            lambda _k, t: self.train_progress.update(t.scalars, _at=time.monotonic()),
        )
        self.bus.subscribe(
            self.bus.keys.operator_requests_all(),
            OperatorRequest,
            lambda _k, req: self._operator_needed(req),
        )
        self._wait_for_roles(("store", "learner", "success"))
        self.wait_for_learners()
        if self.recipe.cells == "fleet":
            from autoil.recipe.dispatch import Dispatcher

            self.dispatcher = Dispatcher(self.bus, lease_s=self.recipe.lease_s)
            for w in self.warnings:
                say(f"warning: {w}")
            say(
                "cells = fleet: the trials go to the cells that join; add one with: autoil "
                f"actor --join --cell CELL --env {self.recipe.task} --config {self.config_path} "
                f"--connect {self.endpoint}"
            )

    def _operator_needed(self, req: Any) -> None:
        """Print the request; in simulation, resolve it after ``sim_operator_s``."""
        s = self.recipe.sim_operator_s
        say(
            f"  operator needed at {req.cell}: {req.reason[:200]} ("
            + (
                f"a simulated operator resolves it in {s:g} s)"
                if s
                else f"resolve it with: autoil operator --resolve {req.request_id} --seconds S "
                f"--connect {self.endpoint})"
            )
        )
        if s:
            timer = threading.Timer(s, self._resolve, (req.request_id, s))
            timer.daemon = True
            timer.start()

    def _resolve(self, request_id: str, seconds: float) -> None:
        from bus.messages import OperatorResolution

        if self.bus is None:
            return
        with contextlib.suppress(BusError, AttributeError):
            self.bus.put(
                self.bus.keys.operator_resolution(request_id),
                OperatorResolution(
                    request_id=request_id,
                    operator="simulated-operator",
                    seconds=seconds,
                    note="autoil run: recipe.sim_operator_s",
                    t_unix_ns=time.time_ns(),
                ),
            )

    def _wait_for_roles(self, roles: tuple[str, ...], timeout_s: float = 60.0) -> None:
        def missing() -> list[str]:
            alive = {role for role, _ in self.bus.alive()}
            return [r for r in roles if r not in alive]

        self._wait_until(
            missing,
            timeout_s,
            lambda gone: (
                f"no {', '.join(gone)} on the bus at {self.endpoint} after {timeout_s:.0f} s: "
                "start them (see deploy/README.md) or run without --connect"
            ),
        )

    def _wait_until(
        self, missing: Callable[[], list[str]], timeout_s: float, error: Callable[[list[str]], str]
    ) -> None:
        """Until ``missing()`` is empty (while the run's own services stay up); RecipeError with
        ``error(what is still missing)`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while gone := missing():
            self.procs.check(self.services)
            if time.monotonic() > deadline:
                raise RecipeError(error(gone))
            time.sleep(0.3)

    def learners_needed(self) -> dict[str, str]:
        """{policy: its learner's ``--variant``} of every policy this recipe trains: ``""`` for
        algorithm A (``[policy]``, pi_0), ``"b"`` for B (``[policy_b]``, rounds >= 1)."""
        out = {self.experiment.policy.name: ""}
        if self.experiment_b is not None and self.recipe.rounds:
            out.setdefault(self.experiment_b.policy.name, "b")
        return out

    def wait_for_learners(self, timeout_s: float = 60.0) -> None:
        """Before any stage: a learner on the bus serves each policy of :meth:`learners_needed`
        (its heartbeat's ``policy``), so a missing one is named now, not at train-1 after
        minutes of collection."""
        from bus.liveness import survey

        need, served = self.learners_needed(), set()

        def missing() -> list[str]:
            served.clear()  # the learners alive now
            served.update(m.info.get("policy") for m in survey(self.bus) if m.role == "learner")
            return [p for p in need if p not in served]

        def error(gone: list[str]) -> str:
            start = "; ".join(
                f"for '{p}' ([policy{'_' + need[p] if need[p] else ''}]): autoil learner --config "
                f"{self.config_path}"
                + (f" --variant {need[p]} --id learner-{need[p]}" if need[p] else "")
                for p in gone
            )
            have = ", ".join(sorted(p for p in served if p)) or "none"
            return (
                f"no learner on the bus at {self.endpoint} trains "
                f"{', '.join(repr(p) for p in gone)} (learners serve: {have}); this recipe "
                f"needs one per policy. Start one {start} (see deploy/README.md)"
            )

        self._wait_until(missing, timeout_s, error)

    def close(self) -> None:
        if self.dispatcher is not None:
            self.dispatcher.close()
            self.dispatcher = None
        self.procs.stop_all()
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Every stage not finished yet, then the report; returns the report."""
        from autoil.results import report

        stages = self.recipe.stages()
        done = [s for s in stages if s in self.state.stages]
        if done:
            say(f"resuming {self.state.run_id}: finished {', '.join(done)}")
        else:
            say(f"run {self.state.run_id}: {' -> '.join(stages)}; out {self.out}")
        for stage in snapshots_owed(self.snapshots, done):
            self.snapshot(stage)  # a crash came between the stage and its snapshot
        try:
            self.start_services()
            for stage in stages:
                if stage in self.state.stages:
                    continue
                kind, _, rnd = stage.partition("-")
                t0, started = time.monotonic(), time.time()
                say(f"stage {stage}: started")
                self.placed = {}
                record = {**stages_mod.STAGES, **strategies.STAGES}[kind](self, int(rnd or 0))
                record.update(started_unix=started, wall_s=round(time.monotonic() - t0, 2))
                if self.placed:  # fleet: which cells ran the stage's trials
                    record["placement"] = self.placed
                self.state.stages[stage] = record
                self.state.stage_keys[stage] = self.keys[stage]
                self.snapshot(stage)  # before state.json: a crash in between redoes the stage
                self.state.save(self.state_path)
                say(f"stage {stage}: done in {record['wall_s']:.0f} s")
            rep = report.build(self)
        finally:
            self.close()
        report.write(rep, self.out, None if self.connect else self.out / "store")
        return rep

    def snapshot(self, stage: str) -> None:
        """Leave the run as it is after ``stage`` in its ``--snapshot-after`` folder (once)."""
        dst = self.snapshots.get(stage)
        if dst is not None and not dst.exists():
            copy_run(self.out, dst, dataclasses.asdict(self.state))
            say(f"snapshot after {stage}: {dst}")

    # -- for the stages --------------------------------------------------------------------------
    def rows(
        self, collection: str | None = "", *, duplicates: bool = False, **query: Any
    ) -> list[Any]:
        """The run's index rows matching ``query`` (``EpisodeQuery`` fields) of ``collection``
        (``EpisodeRow.collection``; "" the ordinary collections; None every one), in commit
        order; a trial committed twice once (its first row) unless ``duplicates``."""
        from bus.messages import EpisodeQuery
        from episodes.store_client import list_episodes
        from episodes.trials import first_per_trial

        rows = list_episodes(
            self.bus, EpisodeQuery(task=self.recipe.task, run_id=self.state.run_id, **query)
        )
        if not duplicates:
            rows = first_per_trial(rows)  # a trial that committed twice counts once
        return rows if collection is None else [x for x in rows if x.collection == collection]

    def experiment_of(self, rnd: int) -> Any:
        """The experiment (policy, train, data) that trains round ``rnd``'s policy: A for
        pi_0, B (``[policy_b]``, when given) for rounds >= 1."""
        return self.experiment_b if rnd and self.experiment_b is not None else self.experiment

    def policy_of(self, rnd: int) -> str:
        """The name of round ``rnd``'s policy (its checkpoints and announcements)."""
        return self.experiment_of(rnd).policy.name

    def split(self, n: int) -> list[int]:
        k = self.recipe.actors
        return [n // k + (1 if i < n % k else 0) for i in range(k)]

    def run_cells(
        self,
        stage: str,
        rnd: int,
        policy: str,
        counts: list[int],
        progress: Callable[[], str],
        *,
        source: str,
        seeds: list[int],
        version: str = "",
        version_round: int = -1,
        resets: bool = False,
        horizon: int = 0,
        success_rule: str = "",
        batch: int = 0,
        variant: str = "",
        collection: str = "",
        explicit_ids: tuple[str, ...] = (),
        by_operator: bool = False,
    ) -> None:
        """Run cell k for ``counts[k]`` episodes (seeds ``seeds[k] + j`` unless following
        resets; a ``learned`` policy runs checkpoint ``version`` of round ``version_round``'s
        policy; ``horizon`` steps at most, 0: the task's default; ``success_rule``: how episodes
        are scored, empty: ``recipe.success_rule``; ``batch``: which of a stage's collection batches
        this is, for disjoint reset seeds; ``variant``: the cells' out-of-distribution variant,
        actors.sim.variants, positions through the reset service when following resets;
        ``collection``: the episodes' ``actor.collection`` label; ``explicit_ids``: the reset
        service targets only the initial states of these stored episodes, set up by a person
        with ``by_operator``) and wait for all, printing ``progress()`` every few seconds."""
        success_rule = success_rule or self.recipe.success_rule
        if self.recipe.cells == "fleet":
            if explicit_ids:
                raise RecipeError(f"{stage}: explicit initial states need cells = 'local'")
            from autoil.recipe import fleet

            self.placed[stage] = fleet.run_stage(
                self,
                stage,
                rnd,
                policy,
                counts,
                seeds,
                progress,
                source=source,
                version=version,
                version_round=version_round,
                horizon=horizon,
                success_rule=success_rule,
                variant=variant,
                collection=collection,
            )
            return
        from autoil.recipe import local

        local.run_stage(
            self,
            stage,
            rnd,
            policy,
            counts,
            progress,
            source=source,
            seeds=seeds,
            version=version,
            version_round=version_round,
            resets=resets,
            horizon=horizon,
            success_rule=success_rule,
            batch=batch,
            variant=variant,
            collection=collection,
            explicit_ids=explicit_ids,
            by_operator=by_operator,
        )

    def wait_committed(
        self, count: Callable[[], int], want: int, what: str, timeout_s: float = 60.0
    ) -> None:
        """Wait until ``count() >= want`` (the last commits and tags reach the index)."""
        deadline = time.monotonic() + timeout_s
        while (n := count()) < want:
            if time.monotonic() > deadline:
                raise RecipeError(
                    f"only {n} of {want} {what} reached the store in time; see {self.procs.logs}"
                )
            time.sleep(0.5)
