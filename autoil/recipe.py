"""The recipe conductor behind ``autoil run``: stages, their state on disk, resume.

The recipe (DESIGN.md) as stages, run in order; each finished stage is written to
``DIR/state.json`` (atomically) with what it produced, so a killed run resumes after its last
finished stage (``--resume``):

* ``human`` - N_H human demonstrations (``recipe.human``: the scripted demonstrator on the run's
  own cells, or a robomimic file imported over the bus); round 0, ``source = human``;
* ``train-0`` - algorithm A (``[train]``, ``mode = scratch``) on the human demonstrations;
* ``eval-0`` - the policy on ``eval_trials`` seeded trials (trial i starts from seed
  ``eval_seed + i``, the same starts for every policy), rolled out by the run's cells with the
  version pinned and stored as ``source = evaluation``; success = the simulator's ground truth;
* for i in 1..M: ``collect-i`` (N_A rollouts of pi_{i-1}, tagged by the success service; the
  filter F keeps the successes by default), ``train-i`` (algorithm B: ``train_mode`` on the
  human demos plus the kept rollouts of rounds 1..i, mixed as ``[data]`` says), ``eval-i``.

Every collection stage runs the run's K cells (``autoil actor`` processes) through the reset
service (``recipe.resets``): a fresh ``autoil reset`` per stage, its accounting file kept in the
stage's directory for the effort account. A stage interrupted half-way is redone on resume, but
episodes it already committed count: collection only adds what is missing, and an evaluation
keeps the first rollout per seed.

Services (store, success, learner) run for the whole run as local processes (``LocalServices``)
on a loopback peer network, or are already running elsewhere (``--connect``: only the cells run
here). Every service's output goes to ``DIR/logs/<name>.log``; a service that dies stops the run
with the log to read and what to do.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus import config as cfglib
from bus.config import BusConfig
from bus.errors import BusError, ConfigError
from bus.keys import check_id

REPO = Path(__file__).resolve().parents[1]


class RecipeError(RuntimeError):
    """The run cannot go on; the message says why and what to do."""


@dataclass(frozen=True)
class RecipeConfig:
    """The ``[recipe]`` table: every knob of the recipe (the learner's are ``[policy] [train]
    [data]`` of the same file)."""

    name: str = "run"
    """Run name: the run id is ``<name>-<start time>``; recorded in every episode."""
    task: str = "Lift"
    """robosuite task of every cell."""
    n_human: int = 20
    """N_H: human demonstrations (``human = scripted``)."""
    human: str = "scripted"
    """Where they come from: ``scripted`` (the demonstrator on the run's cells) or ``robomimic``
    (import every demo of ``human_file``)."""
    human_file: str = ""
    """robomimic HDF5 file for ``human = robomimic``."""
    demo_quality: float = 0.9
    """Scripted demonstrator quality (1.0 crisp expert)."""
    rounds: int = 1
    """M: rounds of autonomous collection + retraining."""
    n_autonomous: int = 20
    """N_A: autonomous rollouts collected per round (before the filter)."""
    filter: str = "success"
    """F on autonomous rollouts, by the success service's tags: ``success`` or ``all``."""
    train_mode: str = "scratch"
    """Algorithm B's mode: ``scratch``, ``finetune`` (from pi_{i-1}) or ``pretrain_finetune``."""
    steps_first: int = 0
    """Gradient steps of round 0 (0: ``[train].steps``)."""
    steps: int = 0
    """Gradient steps of rounds >= 1 (0: ``[train].steps``)."""
    eval_trials: int = 200
    """Seeded evaluation trials per policy."""
    eval_seed: int = 100_000
    """Trial i starts from seed ``eval_seed + i``."""
    actors: int = 2
    """K: cells (``autoil actor`` processes) of the run."""
    resets: bool = True
    """Collection runs through ``autoil reset`` (plans, verification, accounting)."""
    reset_fail_prob: float = 0.0
    """Simulation: injected failure probability of every reset primitive."""
    sim_operator_s: float = 20.0
    """Simulation: a simulated operator resolves every operator request (a reset that failed
    ``max_retries + 1`` times) after this many seconds, counted as operator time in the effort
    account; 0: wait for a person (``autoil operator --resolve ID --seconds S``)."""
    stage_timeout_s: float = 6 * 3600.0
    """A stage taking longer than this stops the run."""

    def __post_init__(self) -> None:
        check_id(self.name, "recipe.name")
        check_id(self.task, "recipe.task")
        if self.human not in ("scripted", "robomimic"):
            raise ValueError(f"recipe.human must be 'scripted' or 'robomimic', got {self.human!r}")
        if self.human == "robomimic" and not self.human_file:
            raise ValueError("recipe.human = 'robomimic' needs recipe.human_file")
        if self.filter not in ("success", "all"):
            raise ValueError(f"recipe.filter must be 'success' or 'all', got {self.filter!r}")
        if self.train_mode not in ("scratch", "finetune", "pretrain_finetune"):
            raise ValueError(f"recipe.train_mode: unknown mode {self.train_mode!r}")
        for name in ("n_human", "rounds", "n_autonomous", "steps_first", "steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"recipe.{name} must be >= 0")
        if self.eval_trials < 1 or self.actors < 1:
            raise ValueError("recipe.eval_trials and recipe.actors must be >= 1")
        if not 0.0 <= self.sim_operator_s <= 3600.0:
            raise ValueError("recipe.sim_operator_s must lie in [0, 3600]")
        if not 0.0 <= self.reset_fail_prob < 1.0:
            raise ValueError("recipe.reset_fail_prob must lie in [0, 1)")

    def stages(self) -> list[str]:
        out = ["human", "train-0", "eval-0"]
        for i in range(1, self.rounds + 1):
            out += [f"collect-{i}", f"train-{i}", f"eval-{i}"]
        return out


@dataclass
class RunState:
    """``DIR/state.json``: the run id, the config's hash and every finished stage's record."""

    run_id: str
    config_hash: str
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> RunState:
        data = json.loads(path.read_text())
        return cls(data["run_id"], data["config_hash"], dict(data["stages"]))

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True))
        os.replace(tmp, path)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent(sig: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets ``sig`` when the conductor dies (even by kill -9), so no
    orphan keeps the run's store or spools locked."""

    def set_signal() -> None:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)  # PR_SET_PDEATHSIG

    return set_signal


class Procs:
    """The run's child processes: ``autoil`` subcommands with logs in ``DIR/logs``."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, wait_for: str | None = None, timeout_s: float = 120.0,
              death_signal: int = signal.SIGTERM) -> subprocess.Popen:  # fmt: skip
        """Start ``autoil ARGS``; services stop cleanly (SIGTERM) when the conductor dies, cells
        are killed (``death_signal=SIGKILL``: a graceful cell would first finish its episode;
        its spool keeps every finished episode for the next run)."""
        log_path = self.logs / f"{name}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        with log_path.open("a") as log:
            log.write(f"\n--- {time.strftime('%Y-%m-%d %H:%M:%S')} autoil {' '.join(args)}\n")
            log.flush()
            proc = subprocess.Popen([sys.executable, "-m", "autoil.cli", *args], stdout=log,
                                    stderr=subprocess.STDOUT, cwd=REPO, env=env,
                                    preexec_fn=_die_with_parent(death_signal))  # fmt: skip
        self.running[name] = proc
        start = log_path.stat().st_size if wait_for else 0
        deadline = time.monotonic() + timeout_s
        while wait_for:
            text = log_path.read_text(errors="replace")
            if wait_for in text[max(0, start - 4096):]:
                break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RecipeError(f"{name} did not start (exit {proc.poll()}); its log "
                                  f"{log_path}:\n{_tail(log_path)}")  # fmt: skip
            time.sleep(0.2)
        return proc

    def check(self, names: list[str]) -> None:
        """Raise RecipeError when one of ``names`` has exited."""
        for name in names:
            proc = self.running.get(name)
            if proc is not None and proc.poll() is not None:
                log_path = self.logs / f"{name}.log"
                raise RecipeError(f"{name} exited with code {proc.returncode}; its log {log_path}"
                                  f" ends:\n{_tail(log_path)}\nFix the cause, then rerun with "
                                  "--resume: finished stages are kept.")  # fmt: skip

    def stop(self, name: str, timeout_s: float = 30.0) -> int | None:
        proc = self.running.pop(name, None)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.terminate()
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def stop_all(self) -> None:
        for name in list(self.running)[::-1]:
            if name != "viewer":
                self.stop(name)
        self.stop("viewer")  # last: it flushes the recording


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def say(text: str) -> None:
    print(f"[autoil run {time.strftime('%H:%M:%S')}] {text}", flush=True)


class Conductor:
    """Runs the stages of one run directory."""

    def __init__(self, config_path: Path, out: Path, *, resume: bool = False,
                 connect: tuple[str, ...] = (), telemetry: bool = False,
                 bus_args: tuple[str, ...] = (), secrets: Path | None = None):  # fmt: skip
        # absolute: the children run in the repository, not in the caller's directory
        self.config_path, self.out = Path(config_path).resolve(), Path(out).resolve()
        self.data = cfglib.read_toml(str(self.config_path))
        self.recipe = cfglib.load(RecipeConfig, self.data, "recipe")
        from learner.train import load_experiment

        self.experiment = load_experiment({k: v for k, v in self.data.items()
                                           if k in ("policy", "train", "data")})  # fmt: skip
        self.policy = self.experiment.policy.name
        self.human_file = str(Path(self.recipe.human_file).resolve()) if (
            self.recipe.human_file) else ""  # fmt: skip
        self.connect, self.telemetry, self.bus_args = connect, telemetry, bus_args
        self.secrets = Path(secrets) if secrets is not None else None
        if self.secrets is not None:
            missing = [r for r in ("actor", "reset", "operator")
                       if not (self.secrets / f"client-{r}.json5").is_file()]  # fmt: skip
            if missing:
                raise ConfigError(f"--fleet-secrets {self.secrets}: no client-{missing[0]}.json5 "
                                  "(make them with broker_cfg/make_fleet_secrets.py)")  # fmt: skip
        self.out.mkdir(parents=True, exist_ok=True)
        self.state_path = self.out / "state.json"
        chash = cfglib.config_hash({"recipe": self.recipe, "experiment": self.experiment})
        if self.state_path.exists():
            if not resume:
                raise RecipeError(f"{self.out} already holds a run (state.json): pass --resume to "
                                  "continue it, or choose another --out")  # fmt: skip
            self.state = RunState.load(self.state_path)
            if self.state.config_hash != chash:
                raise RecipeError(f"{self.config_path} differs from the config this run started "
                                  f"with (hash {self.state.config_hash}, now {chash}); resume "
                                  "with the same file, or start a new --out")  # fmt: skip
        else:
            self.state = RunState(f"{self.recipe.name}-{time.strftime('%Y%m%d-%H%M%S')}", chash)
            self.state.save(self.state_path)
        (self.out / "config.toml").write_text(self.config_path.read_text())
        self.procs = Procs(self.out / "logs")
        self.endpoint = connect[0] if connect else f"tcp/127.0.0.1:{_free_port()}"
        self.services: list[str] = []
        self.bus: Any = None
        self.public_key: Path | None = None
        """Embedded runs: the learner signs checkpoints, the cells accept only signed ones."""
        self.train_progress: dict[str, float] = {}
        """The newest ``train`` telemetry of the learner (step, loss, samples/s)."""

    # -- services -------------------------------------------------------------------------------
    def _bus_flags(self, role: str = "operator") -> list[str]:
        """Bus flags of a child of ``role``: its own client config with ``--fleet-secrets``."""
        if self.secrets is not None:
            return ["--connect", self.endpoint, "--config",
                    str(self.secrets / f"client-{role}.json5")]  # fmt: skip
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
            sign = ["--set", f'learner.signing_key="{keys / (KEY_NAME + ".key")}"'] if signed else []
            self.procs.start("store", "store", "--root", str(self.out / "store"), "--listen",
                             self.endpoint, *cfg, *self.bus_args, wait_for="serving")  # fmt: skip
            self.procs.start("success", "success", *self._bus_flags(), *cfg, wait_for="tagging")
            self.procs.start("learner", "learner", *cfg, "--work-dir", str(self.out / "learner"),
                             *sign, *self._bus_flags(), wait_for="serving")  # fmt: skip
            self.services = ["store", "success", "learner"]
            say(f"services up on {self.endpoint} (store {self.out / 'store'}, logs "
                f"{self.procs.logs})")  # fmt: skip
        if self.telemetry:  # one Rerun recording of the whole run: DIR/telemetry.rrd
            from telemetry.embedded import viewer_args

            fleet = cfglib.load(BusConfig, self.data, "bus").fleet
            self.procs.start("viewer", *viewer_args(self.endpoint, fleet, self.state.run_id,
                                                    save=self.out / "telemetry.rrd"),
                             *self._bus_flags()[2:], wait_for="recording")  # fmt: skip
            say(f"telemetry: {self.out / 'telemetry.rrd'} (live: autoil viewer --spawn "
                f"--connect {self.endpoint})")  # fmt: skip
        from bus.messages import OperatorRequest, Telemetry
        from bus.session import Bus

        zcfg = self.bus_args[1] if self.bus_args[:1] == ("--config",) else ""
        if self.secrets is not None:
            zcfg = str(self.secrets / "client-operator.json5")
        bus_cfg = dataclasses.replace(  # the file's [bus] table (e.g. the fleet name) too
            cfglib.load(BusConfig, self.data, "bus"), connect=(self.endpoint,),
            mode="client" if self.connect else "peer", zenoh_config=zcfg)  # fmt: skip
        self.bus = Bus(bus_cfg, "recipe", f"recipe-{os.getpid()}")
        self.bus.subscribe(self.bus.keys.telemetry_stream_all("train"), Telemetry,
                           lambda _k, t: self.train_progress.update(t.scalars))  # fmt: skip
        self.bus.subscribe(self.bus.keys.operator_requests_all(), OperatorRequest,
                           lambda _k, req: self._operator_needed(req))  # fmt: skip
        self._wait_for_roles(("store", "learner", "success"))

    def _operator_needed(self, req: Any) -> None:
        """Print the request; in simulation, resolve it after ``sim_operator_s``."""
        s = self.recipe.sim_operator_s
        say(f"  operator needed at {req.cell}: {req.reason[:200]} ("
            + (f"a simulated operator resolves it in {s:g} s)" if s else
               f"resolve it with: autoil operator --resolve {req.request_id} --seconds S "
               f"--connect {self.endpoint})"))  # fmt: skip
        if s:
            timer = threading.Timer(s, self._resolve, (req.request_id, s))
            timer.daemon = True
            timer.start()

    def _resolve(self, request_id: str, seconds: float) -> None:
        from bus.messages import OperatorResolution

        if self.bus is None:
            return
        with contextlib.suppress(BusError, AttributeError):
            self.bus.put(self.bus.keys.operator_resolution(request_id), OperatorResolution(
                request_id=request_id, operator="simulated-operator", seconds=seconds,
                note="autoil run: recipe.sim_operator_s", t_unix_ns=time.time_ns()))  # fmt: skip

    def _wait_for_roles(self, roles: tuple[str, ...], timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            alive = {role for role, _ in self.bus.alive()}
            missing = [r for r in roles if r not in alive]
            if not missing:
                return
            self.procs.check(self.services)
            if time.monotonic() > deadline:
                raise RecipeError(f"no {', '.join(missing)} on the bus at {self.endpoint} after "
                                  f"{timeout_s:.0f} s: start them (see deploy/README.md) or run "
                                  "without --connect")  # fmt: skip
            time.sleep(0.3)

    def close(self) -> None:
        self.procs.stop_all()
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Every stage not finished yet, then the report; returns the report."""
        from autoil import report

        stages = self.recipe.stages()
        done = [s for s in stages if s in self.state.stages]
        if done:
            say(f"resuming {self.state.run_id}: finished {', '.join(done)}")
        else:
            say(f"run {self.state.run_id}: {' -> '.join(stages)}; out {self.out}")
        try:
            self.start_services()
            for stage in stages:
                if stage in self.state.stages:
                    continue
                kind, _, rnd = stage.partition("-")
                t0, started = time.monotonic(), time.time()
                say(f"stage {stage}: started")
                record = getattr(self, f"_stage_{kind}")(int(rnd or 0))
                record.update(started_unix=started, wall_s=round(time.monotonic() - t0, 2))
                self.state.stages[stage] = record
                self.state.save(self.state_path)
                say(f"stage {stage}: done in {record['wall_s']:.0f} s")
            rep = report.build(self)
        finally:
            self.close()
        report.write(rep, self.out, None if self.connect else self.out / "store")
        return rep

    # -- stage helpers --------------------------------------------------------------------------
    def rows(self, **query: Any) -> list[Any]:
        from bus.messages import EpisodeQuery
        from episodes.store_client import list_episodes

        return list_episodes(self.bus, EpisodeQuery(task=self.recipe.task,
                                                    run_id=self.state.run_id, **query))  # fmt: skip

    def _split(self, n: int) -> list[int]:
        k = self.recipe.actors
        return [n // k + (1 if i < n % k else 0) for i in range(k)]

    def _run_cells(self, stage: str, rnd: int, policy: str, counts: list[int],
                   progress: Callable[[], str], *, source: str, seeds: list[int],
                   version: str = "", resets: bool = False) -> None:  # fmt: skip
        """Run cell k for ``counts[k]`` episodes (seeds ``seeds[k] + j`` unless following
        resets) and wait for all, printing ``progress()`` every few seconds."""
        stage_dir = self.out / "stages" / stage
        stage_dir.mkdir(parents=True, exist_ok=True)
        names: list[str] = []
        if resets:
            seed0 = 1_000_000 * (rnd + 1) + 100_000 * int(stage.startswith("human")) + int(
                time.time()) % 100_000  # fresh rho_0 seeds per stage and attempt  # fmt: skip
            self.procs.start(f"reset-{stage}", "reset", *self._bus_flags("reset"), "--config",
                             str(self.config_path), "--accounting",
                             str(stage_dir / "reset_accounting.json"), "--set",
                             f"reset.seed0={seed0}", "--set", f'reset.task="{self.recipe.task}"',
                             wait_for="serving")  # fmt: skip
            names.append(f"reset-{stage}")
        cells = []
        for k, n in enumerate(counts):
            if n <= 0:
                continue
            name = f"{stage}-cell-{k}"
            args = ["actor", "--cell", f"cell-{k}", "--env", self.recipe.task, "--policy", policy,
                    "--episodes", str(n), "--seed", str(seeds[k]), "--config",
                    str(self.config_path), "--spool", str(self.out / "spool" / f"cell-{k}"),
                    "--set", f'actor.run_id="{self.state.run_id}"', "--set", f"actor.round={rnd}",
                    "--set", f'actor.source="{source}"', "--set",
                    f"actor.quality={self.recipe.demo_quality}", *self._bus_flags("actor")]  # fmt: skip
            if policy == "learned":
                args += ["--checkpoint-policy", self.policy, "--checkpoint-version", version]
                if self.public_key is not None:
                    args += ["--set", f'actor.checkpoint_public_key="{self.public_key}"']
            if resets:
                args += ["--follow-resets", "--reset-fail-prob", str(self.recipe.reset_fail_prob)]
            if self.telemetry:
                args += ["--telemetry"]
            self.procs.start(name, *args, death_signal=signal.SIGKILL)
            cells.append(name)
        deadline = time.monotonic() + self.recipe.stage_timeout_s
        last = 0.0
        try:
            while any(self.procs.running[c].poll() is None for c in cells):
                self.procs.check(self.services + names)
                if time.monotonic() > deadline:
                    raise RecipeError(f"stage {stage} ran past recipe.stage_timeout_s; logs in "
                                      f"{self.procs.logs}")  # fmt: skip
                if time.monotonic() - last > 10:
                    last = time.monotonic()
                    with contextlib.suppress(BusError):
                        say(f"  {stage}: {progress()}")
                time.sleep(0.5)
            for c in cells:
                code = self.procs.stop(c)
                if code != 0:
                    raise RecipeError(f"{c} exited with code {code}; its log "
                                      f"{self.procs.logs / (c + '.log')} ends:\n"
                                      f"{_tail(self.procs.logs / (c + '.log'))}\nFix the cause, "
                                      "then rerun with --resume")  # fmt: skip
        finally:
            for c in cells:
                self.procs.stop(c)
            for n in names:
                self.procs.stop(n)

    def _wait_committed(self, count: Callable[[], int], want: int, what: str,
                        timeout_s: float = 60.0) -> int:  # fmt: skip
        """Wait until ``count() >= want`` (the last commits and tags reach the index)."""
        deadline = time.monotonic() + timeout_s
        while (n := count()) < want:
            if time.monotonic() > deadline:
                raise RecipeError(f"only {n} of {want} {what} reached the store in time; see "
                                  f"{self.procs.logs}")  # fmt: skip
            time.sleep(0.5)
        return n

    # -- stages ---------------------------------------------------------------------------------
    def _stage_human(self, _rnd: int) -> dict[str, Any]:
        r = self.recipe
        if r.human == "robomimic":
            if not self.rows(source="human"):
                log = self.procs.logs / "import.log"
                with log.open("a") as f:
                    code = subprocess.run(
                        [sys.executable, "-m", "autoil.cli", "episodes", "import", "--format",
                         "robomimic", self.human_file, "--task", r.task, "--run-id", self.state.run_id,
                         *self._bus_flags()], stdout=f, stderr=subprocess.STDOUT, cwd=REPO,
                    ).returncode  # fmt: skip
                if code != 0:
                    raise RecipeError(f"importing {self.human_file} failed; see {log}")
        else:
            have = len(self.rows(source="human"))
            missing = r.n_human - have
            if missing > 0:
                if have:
                    say(f"  human: {have} demonstrations already stored, collecting {missing}")

                def progress() -> str:
                    rows = self.rows(source="human")
                    ok = sum(bool(x.env_success) for x in rows)
                    return f"{len(rows)}/{r.n_human} demonstrations ({ok} successful)"

                seeds = [10_000 * k + have for k in range(r.actors)]
                self._run_cells("human", 0, "scripted", self._split(missing), progress,
                                source="human", seeds=seeds, resets=r.resets)  # fmt: skip
            self._wait_committed(lambda: len(self.rows(source="human")), r.n_human, "demos")
        rows = self.rows(source="human")
        if not rows:
            raise RecipeError("no human demonstrations: nothing to train on")
        return {"episodes": len(rows), "successes": sum(bool(x.env_success) for x in rows),
                "operator_s": round(sum(x.operator_s for x in rows), 2)}  # fmt: skip

    def _stage_collect(self, rnd: int) -> dict[str, Any]:
        r = self.recipe
        version = self.state.stages[f"train-{rnd - 1}"]["version"]

        def count() -> int:
            return len(self.rows(source="autonomous", round=rnd))

        def progress() -> str:
            rows = self.rows(source="autonomous", round=rnd)
            ok = sum(x.label == "success" for x in rows)
            return f"{len(rows)}/{r.n_autonomous} rollouts of {version} ({ok} tagged success)"

        have = count()
        if have < r.n_autonomous:
            seeds = [2_000_000 + 100_000 * rnd + 10_000 * k + have for k in range(r.actors)]
            self._run_cells(f"collect-{rnd}", rnd, "learned", self._split(r.n_autonomous - have),
                            progress, source="autonomous", seeds=seeds, version=version,
                            resets=r.resets)  # fmt: skip
        self._wait_committed(count, r.n_autonomous, "rollouts")
        # every rollout tagged (the success service may lag the last commits a little)
        self._wait_committed(lambda: count() - len(self.rows(source="autonomous", round=rnd,
                                                             label="untagged")),
                             r.n_autonomous, "tagged rollouts (is the success service "
                             "tagging? see its log)")  # fmt: skip
        rows = self.rows(source="autonomous", round=rnd)
        return {"policy_version": version, "rollouts": len(rows),
                "tagged_success": sum(x.label == "success" for x in rows),
                "env_success": sum(bool(x.env_success) for x in rows)}  # fmt: skip

    def _stage_train(self, rnd: int) -> dict[str, Any]:
        from bus.messages import TrainRequest, TrainResult

        r = self.recipe
        mode = "scratch" if rnd == 0 else r.train_mode
        steps = (r.steps_first if rnd == 0 else r.steps) or self.experiment.train.steps
        params = {"run_id": self.state.run_id, "max_round": str(rnd), "filter": r.filter}
        if mode == "finetune":
            params["init_version"] = self.state.stages[f"train-{rnd - 1}"]["version"]
        request_id = f"{self.state.run_id}-train-{rnd}-{int(time.time())}"
        results: list[TrainResult] = []
        done = threading.Event()

        def on_result(_k: str, res: TrainResult) -> None:
            results.append(res)
            done.set()

        self.bus.subscribe(self.bus.keys.train_result(request_id), TrainResult, on_result)
        self.train_progress.clear()
        req = TrainRequest(request_id=request_id, policy=self.policy, round=rnd, mode=mode,
                           steps=steps, params=params)  # fmt: skip
        ack = self.bus.query(self.bus.keys.train_request(), req, TrainResult, timeout_s=30)
        if not ack.ok:
            raise RecipeError(f"the learner refused round {rnd}: {ack.reason}")
        t0 = time.monotonic()
        last = 0.0
        while not done.wait(1.0):
            self.procs.check(self.services)
            if time.monotonic() - t0 > r.stage_timeout_s:
                raise RecipeError(f"training round {rnd} ran past recipe.stage_timeout_s")
            if time.monotonic() - last > 15:
                last = time.monotonic()
                elapsed = time.monotonic() - t0
                say(f"  train-{rnd}: {_train_progress(self.train_progress, steps, elapsed)}")
        res = results[0]
        if not res.ok:
            raise RecipeError(f"training round {rnd} failed: {res.reason}; see "
                              f"{self.procs.logs / 'learner.log'}")  # fmt: skip
        human = self.rows(source="human")
        label = "success" if r.filter == "success" else None
        auto = [x for x in self.rows(source="autonomous", label=label) if x.round <= rnd]
        m = dict(res.metrics)
        if int(m.get("data/episodes", -1)) != len(human) + len(auto):
            raise RecipeError(f"the learner trained on {m.get('data/episodes')} episodes, the "
                              f"store lists {len(human) + len(auto)} for round {rnd}")  # fmt: skip
        return {"version": res.version, "mode": mode, "steps": steps, "request_id": request_id,
                "metrics": m, "human_ids": sorted(x.episode_id for x in human),
                "autonomous_ids": sorted(x.episode_id for x in auto),
                "autonomous_by_round": {str(i): sum(x.round == i for x in auto)
                                        for i in range(1, rnd + 1)}}  # fmt: skip

    def _stage_eval(self, rnd: int) -> dict[str, Any]:
        r = self.recipe
        version = self.state.stages[f"train-{rnd}"]["version"]
        wanted = set(range(r.eval_seed, r.eval_seed + r.eval_trials))

        def firsts() -> dict[int, Any]:
            out: dict[int, Any] = {}
            for x in self.rows(source="evaluation", policy_version=version):
                if x.seed in wanted and x.seed not in out:
                    out[x.seed] = x
            return out

        def progress() -> str:
            f = firsts()
            ok = sum(bool(x.env_success) for x in f.values())
            return f"{len(f)}/{r.eval_trials} trials of {version} ({ok} successes)"

        have = firsts()
        if len(have) < r.eval_trials:
            # cell k: a contiguous block of the trial seeds (the whole set again on resume;
            # only the first rollout per seed counts)
            counts = self._split(r.eval_trials)
            seeds = [r.eval_seed + sum(counts[:k]) for k in range(r.actors)]
            self._run_cells(f"eval-{rnd}", rnd, "learned", counts, progress, source="evaluation",
                            seeds=seeds, version=version)  # fmt: skip
        f = self._wait_first_seeds(firsts, r.eval_trials)
        from autoil.eval_cmd import wilson_interval

        ok = sum(bool(x.env_success) for x in f.values())
        lo, hi = wilson_interval(ok, len(f))
        return {"policy_version": version, "trials": len(f), "successes": ok,
                "success_rate": ok / len(f), "ci95": [round(lo, 4), round(hi, 4)],
                "seeds": [r.eval_seed, r.eval_seed + r.eval_trials - 1],
                "tag_agreement": sum((x.label == "success") == bool(x.env_success)
                                     for x in f.values()) / len(f),
                "episode_ids": [f[s].episode_id for s in sorted(f)]}  # fmt: skip

    def _wait_first_seeds(self, firsts: Callable[[], dict[int, Any]], n: int) -> dict[int, Any]:
        deadline = time.monotonic() + 60
        while len(f := firsts()) < n:
            if time.monotonic() > deadline:
                raise RecipeError(f"only {len(f)} of {n} evaluation trials reached the store")
            time.sleep(0.5)
        return f


def _train_progress(p: dict[str, float], steps: int, elapsed: float) -> str:
    step = int(p.get("charts/step", 0))
    if not step:
        return f"{elapsed:.0f} s (fetching episodes / building the dataset)"
    eta = elapsed / step * max(0, steps - step)
    return (f"step {step}/{steps} loss {p.get('losses/train', math.nan):.4f} "
            f"{p.get('timing/samples_per_s', 0):.0f} samples/s, ETA {eta:.0f} s")


@contextlib.contextmanager
def conductor(*args: Any, **kwargs: Any) -> Iterator[Conductor]:
    c = Conductor(*args, **kwargs)
    try:
        yield c
    finally:
        c.close()


__all__ = ["Conductor", "ConfigError", "RecipeConfig", "RecipeError", "conductor"]
