"""``autoil learner``: the learner service — trains when asked, stores and announces checkpoints.

    autoil learner --config configs/lift_smoke.toml --work-dir runs/learner --connect tcp/H:7447

A ``TrainRequest`` (query on ``Keys.train_request()``) is acknowledged at once (``TrainResult``
with ``reason="queued"``) and run by the main loop: list the store's episodes over the bus
(human demonstrations, and autonomous rollouts kept by the filter F: ``label = success`` by the
success service's tags, or all), fetch the ones not cached yet (sha256-verified) into
``WORK/cache``, train with the experiment config (``[policy] [train] [data]`` of the same TOML),
upload the checkpoint to the store in chunks, announce it on ``Keys.checkpoint(policy)`` and
publish the final ``TrainResult`` on ``Keys.train_result(request_id)``. The newest announcement
is also served on ``Keys.checkpoint(policy)`` as a queryable, so actors that join late get it.
A request may also name ``params["seed"]`` (the training seed), ``params["announce"] =
"false"`` (store the checkpoint, announce nothing: a novelty ensemble's extra members) and
``params["novelty_ensemble"]`` (versions whose disagreement weights the autonomous windows:
``[novelty]``, learner.novelty). With ``learner.auto_train_every = N``, it also trains by
itself whenever N new filtered episodes are in. Training blocks the main loop for minutes, so
its heartbeat allows long stalls.
Under ``torchrun --nproc-per-node W -m autoil.cli learner ...`` rank 0 is this service and every
rank trains, data-parallel (learner.service_ranks).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

from bus import codec
from bus import config as cfglib
from bus.blobs import put_blob
from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve
from bus.keys import check_id
from bus.liveness import Heartbeat
from bus.messages import CheckpointAnnouncement, EpisodeQuery, TrainRequest, TrainResult
from bus.runner import Exit, run_command, serve
from bus.session import Bus
from bus.signing import Signer, require_signing
from episodes.format import write_bytes_atomic
from episodes.store_client import fetch_episode_bytes, get_checkpoint, list_episodes
from learner.dataset import WindowDataset, load_episodes
from learner.distributed import Dist
from learner.novelty import NoveltyConfig
from learner.requests import request_experiment
from learner.selection import select_rows, split_unusable
from learner.service_ranks import Group, follow, join
from learner.train import ExperimentConfig, load_experiment
from learner.variants import experiment_tables
from policies.checkpoint import meta_of_bytes, sidecar_json
from telemetry.publisher import TelemetryPublisher
from telemetry.services import LearnerTelemetry

SHUTDOWN_GRACE_S = 30.0
"""After SIGTERM/SIGINT the service ends within this long, also when its shutdown is stuck
(``bus.flags.stop_on_signals``): it holds no data that a later stop would still deliver."""

log = logging.getLogger("autoil.learner")


@dataclass(frozen=True)
class LearnerConfig:
    """The ``[learner]`` table."""

    node_id: str = "learner-0"
    """Liveliness id ``alive/learner/{node_id}``."""
    work_dir: str = "runs/learner"
    """Episode cache (``cache/``) and training runs (``round-<r>-<request>/``)."""
    autonomous_filter: str = "success"
    """Filter F on autonomous episodes by their newest tag: ``success`` or ``all``."""
    auto_train_every: int = 0
    """Train by itself after this many new filtered episodes (0: only when asked)."""
    auto_train_check_s: float = 10.0
    """With ``auto_train_every``: how often the store is asked for new episodes, seconds."""
    stall_after_s: float = 600.0
    """Heartbeat: the main loop may go this long without a tick while training."""
    signing_key: str = ""
    """Ed25519 private key (PEM; ``python -m bus.signing --out DIR``) that signs every
    checkpoint announcement; empty: announcements go out unsigned (actors that hold a public
    key refuse them) -- on a fleet whose Zenoh config authenticates, an error unless
    ``allow_unsigned``."""
    allow_unsigned: bool = False
    """On an authenticated fleet, announce unsigned checkpoints anyway (warned at start)."""


class Learner:
    """The service's state: the experiment, the bus, the newest announcement."""

    def __init__(
        self,
        bus: Bus,
        cfg: LearnerConfig,
        experiment: ExperimentConfig,
        novelty: NoveltyConfig | None = None,
        group: Group | None = None,
    ):
        """``novelty``: the ``[novelty]`` table, for requests naming an ensemble; ``group``:
        torchrun's ranks that train with this one (learner.service_ranks)."""
        self.bus, self.cfg, self.experiment = bus, cfg, experiment
        self.novelty, self.group = novelty, group or Group(Dist())
        self.policy = experiment.policy.name
        self.work = Path(cfg.work_dir)
        self.cache = self.work / "cache"
        self.cache.mkdir(parents=True, exist_ok=True)
        self.requests: queue.Queue[TrainRequest] = queue.Queue(maxsize=16)
        require_signing(
            bus.authenticated,
            bool(cfg.signing_key),
            cfg.allow_unsigned,
            "the learner needs learner.signing_key",
            "learner.allow_unsigned",
            log,
        )
        self.signer = Signer.from_file(cfg.signing_key) if cfg.signing_key else None
        self.latest: CheckpointAnnouncement | None = None
        self.latest_path: Path | None = None
        self._recover_latest()
        self.selection: list[str] = []
        self.labels: dict[str, str] = {}
        """Episode ids of the newest training selection."""
        self.untagged_skipped: list[str] = []
        """Autonomous episodes the newest selection left out because no tag had reached them."""
        self.error_skipped: list[str] = []
        """...and those it left out because their newest tag is ``error`` (not judged)."""
        self.hb = Heartbeat(bus, state="idle", stall_after_s=cfg.stall_after_s)
        self.hb.tick(policy=self.policy)  # the conductor checks at start that each policy has one
        self.telemetry = LearnerTelemetry(TelemetryPublisher(bus, cfg.node_id))
        bus.queryable(bus.keys.train_request(), TrainRequest, self._on_request)
        bus.queryable(bus.keys.checkpoint(self.policy), None, lambda _k, _r: self.latest)

    def _latest_file(self) -> Path:
        return self.work / f"latest-{self.policy}.announcement"

    def _recover_latest(self) -> None:
        """After a restart: serve the newest announcement again (late joiners get it) and
        fine-tune from its checkpoint, when its weights are still in the work dir."""
        try:
            ann = codec.decode(self._latest_file().read_bytes(), CheckpointAnnouncement)
        except FileNotFoundError:
            return
        except (OSError, MessageError) as exc:
            log.error("ignoring unreadable %s: %s", self._latest_file(), exc)
            return
        path = next(self.work.glob(f"round-*/checkpoints/{ann.version}.safetensors"), None)
        if ann.policy == self.policy and path is not None:
            self.latest, self.latest_path = ann, path
            log.info("recovered the last announced checkpoint %s/%s", ann.policy, ann.version)

    def _on_request(self, _key: str, req: TrainRequest) -> TrainResult:
        if req.policy != self.policy:
            return TrainResult(
                request_id=req.request_id,
                ok=False,
                reason=f"this learner trains {self.policy!r}, not {req.policy!r}",
            )
        try:
            self.requests.put_nowait(req)
        except queue.Full:
            return TrainResult(request_id=req.request_id, ok=False, reason="busy: queue full")
        return TrainResult(request_id=req.request_id, ok=True, reason="queued")

    def sync_episodes(self, req: TrainRequest | None = None) -> dict[str, int]:
        """Fetch every episode the request's selection admits that the cache lacks, and drop the
        cached ones it does not; returns the counts per source.

        Selection: human demonstrations and autonomous rollouts kept by filter F (``success``:
        the newest tag says success; ``all``), restricted by ``req.params``
        (:func:`learner.selection.select_rows`).
        """
        params = dict(req.params) if req is not None else {}
        task = self.experiment.data.tasks[0] if len(self.experiment.data.tasks) == 1 else None
        run_id = params.get("run_id") or None
        human = list_episodes(self.bus, EpisodeQuery(task=task, source="human", run_id=run_id))
        # one listing of the autonomous episodes, split by their newest tag: filter F = success
        # keeps the successes, and an episode no tag has reached yet (its commit announcement
        # lost, the success service behind) is left out and said to be
        auto = list_episodes(self.bus, EpisodeQuery(task=task, source="autonomous", run_id=run_id))
        human, auto, unusable = select_rows(human, auto, params, self.cfg.autonomous_filter)
        rows = human + auto
        for row in rows:
            path = self.cache / f"{row.episode_id}.mcap"
            if not path.exists():
                write_bytes_atomic(path, fetch_episode_bytes(self.bus, row.episode_id))
            self.hb.tick()
        wanted = {f"{r.episode_id}.mcap" for r in rows}
        for stale in self.cache.glob("*.mcap"):  # outside this selection, or re-tagged failure
            if stale.name not in wanted:
                stale.unlink()
        self.selection = sorted(r.episode_id for r in rows)
        self.labels = {r.episode_id: r.label for r in rows if r.label is not None}
        """The newest tag of each selected episode (IDQL's rewards follow them)."""
        self.untagged_skipped, self.error_skipped = split_unusable(unusable)
        for ids, why in (
            (self.untagged_skipped, "have no tag yet"),
            (self.error_skipped, "are tagged error (the success service could not judge them)"),
        ):
            if ids:
                log.warning(
                    "%d autonomous episode(s) %s and are left out of this selection "
                    "(filter F = success): %s",
                    len(ids),
                    why,
                    ", ".join(ids[:10]),
                )
        return {"human": len(human), "autonomous": len(auto)}

    def checkpoint_file(self, version: str) -> Path:
        """The local ``.safetensors`` of this policy's ``version``: trained here, or fetched from
        the store (with a sidecar written from the blob's own header)."""
        check_id(version, "init_version")
        for path in self.work.glob(f"round-*/checkpoints/{version}.safetensors"):
            return path
        blob = get_checkpoint(self.bus, f"{self.policy}.{version}")
        path = self.work / "parents" / f"{version}.safetensors"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, blob)
        path.with_suffix(".json").write_text(sidecar_json(meta_of_bytes(blob)))
        return path

    def run_request(self, req: TrainRequest) -> TrainResult:
        """Train for ``req`` and announce the checkpoint; never raises for bad data."""
        self.hb.tick("training", request=req.request_id)
        self.telemetry.state(f"training {req.request_id}", round=float(req.round))
        counts = self.sync_episodes(req)
        n = sum(counts.values())
        parent = None
        if req.mode == "finetune":
            parent = (
                self.checkpoint_file(req.params["init_version"])
                if ("init_version" in req.params)
                else self.latest_path
            )
        exp = request_experiment(self.experiment, req, parent)
        # the tags already applied filter F: keep every cached autonomous episode
        exp = replace(exp, data=replace(exp.data, autonomous_filter="all"))
        episodes = load_episodes(self.cache, exp.data)
        if not episodes:
            return TrainResult(
                request_id=req.request_id, ok=False, reason=f"no episodes to train on ({n} listed)"
            )
        p = exp.policy
        dataset = WindowDataset(
            episodes, p.input_keys, p.horizon, p.n_obs_steps, p.n_action_steps, labels=self.labels
        )
        out = self.work / f"round-{req.round}-{req.request_id}"
        pre = exp.train.pretrain_steps if exp.train.mode == "pretrain_finetune" else 0
        total = exp.train.steps + pre

        def progress(m: dict[str, float]) -> None:
            self.hb.tick()
            self.telemetry.progress(m)
            log.info(
                "%s: step %d/%d loss %.4f lr %.2e %.0f samples/s",
                req.request_id,
                int(m["charts/step"]),
                total,
                m["losses/train"],
                m["charts/lr"],
                m["timing/samples_per_s"],
            )

        log.info(
            "%s: training %s on %d episodes (%d windows) for %d steps (mode %s, %d of them "
            "pre-training on the autonomous episodes)",
            req.request_id,
            self.policy,
            len(episodes),
            len(dataset),
            total,
            exp.train.mode,
            pre,
        )
        weight, novelty = self._novelty(req, dataset, [e.meta.episode_id for e in episodes], out)
        result = self.group.train(exp, dataset, out, weight, progress)  # every torchrun rank
        ck = result.checkpoint
        path = out / "checkpoints" / f"{ck.version}.safetensors"
        ann = CheckpointAnnouncement(
            policy=ck.policy,
            version=ck.version,
            sha256=ck.sha256,
            size_bytes=ck.size_bytes,
            spec=ck.spec,
            step=ck.step,
            round=req.round,
            parents=tuple(ck.parents),
            t_unix_ns=time.time_ns(),
        )
        ann = self.signer.sign(ann, self.bus.cfg.fleet) if self.signer is not None else ann
        # the sidecar carries the (signed) announcement: pinned actors verify it from the store
        sidecar = json.dumps(
            {**json.loads(sidecar_json(ck)), "announcement": codec.encode(ann).hex()}
        )
        put_blob(
            self.bus,
            self.bus.keys.store_checkpoints("put"),
            f"{ck.policy}.{ck.version}",
            path.read_bytes(),
            sidecar,
        )
        announce = req.params.get("announce", "true") != "false"  # an ensemble member: stored
        if announce:
            write_bytes_atomic(self._latest_file(), codec.encode(ann))
            self.latest, self.latest_path = ann, path
            self.bus.put(self.bus.keys.checkpoint(ck.policy), self.latest)
            self.telemetry.state(
                f"announced {ck.version}", checkpoint_step=float(ck.step), round=float(req.round)
            )
        log.info(
            "%s %s/%s (%d episodes, %.0f s)",
            "stored and announced" if announce else "stored (not announced)",
            ck.policy,
            ck.version,
            len(episodes),
            result.wall_s,
        )
        metrics = dict(
            result.metrics,
            **novelty,
            **{
                "data/episodes": float(len(episodes)),
                "data/human_episodes": float(counts["human"]),
                "data/autonomous_episodes": float(counts["autonomous"]),
                "timing/train_s": result.wall_s,
            },
        )
        metrics["train/steps"] = float(exp.train.steps)
        metrics["data/untagged_skipped"] = float(len(self.untagged_skipped))
        metrics["data/error_skipped"] = float(len(self.error_skipped))
        (out / "data.json").write_text(
            json.dumps(
                {
                    "request": req.request_id,
                    "round": req.round,
                    "episodes": self.selection,
                    "untagged_skipped": self.untagged_skipped,
                    "error_skipped": self.error_skipped,
                },
                indent=1,
            )
        )
        return TrainResult(request_id=req.request_id, ok=True, version=ck.version, metrics=metrics)

    def _novelty(
        self, req: TrainRequest, dataset: WindowDataset, episode_ids: list[str], out: Path
    ) -> tuple:
        """``params["novelty_ensemble"]`` (comma-separated versions of this policy, ``[novelty]
        members`` of them): the ensemble's (sample_weight, metrics) for ``dataset``, the scores
        in ``OUT/novelty.npz`` (learner.novelty); (None, {}) without it."""
        versions = [v for v in req.params.get("novelty_ensemble", "").split(",") if v]
        if not versions:
            return None, {}
        if self.novelty is None:
            raise ConfigError("params.novelty_ensemble: this learner has no [novelty] table")
        from learner.novelty import weight_by_ensemble

        out.mkdir(parents=True, exist_ok=True)
        files = [self.checkpoint_file(v) for v in versions]
        n = int((dataset.window_source == "autonomous").sum())
        log.info(
            "%s: scoring %d autonomous windows with the ensemble %s",
            req.request_id,
            n,
            ", ".join(versions),
        )
        return weight_by_ensemble(dataset, episode_ids, files, self.novelty, out / "novelty.npz")

    def serve(self, stop: threading.Event) -> None:
        """Main loop: take requests (and auto-train triggers) until ``stop`` is set; then the
        ranks, heartbeat and telemetry close."""
        seen = sum(self.sync_episodes().values()) if self.cfg.auto_train_every else 0
        last_check = time.monotonic()

        def step() -> dict[str, str]:
            nonlocal seen, last_check
            try:
                req = self.requests.get(timeout=0.5)
            except queue.Empty:
                self.group.idle()
                due = (
                    self.cfg.auto_train_every
                    and time.monotonic() - last_check >= self.cfg.auto_train_check_s
                )
                if not due:
                    return {"state": "idle"}
                last_check = time.monotonic()  # asked once per interval, not every idle tick
                auto = self._auto_request(seen)
                if auto is None:
                    return {"state": "idle"}
                req = auto
            try:
                result = self.run_request(req)
            except (BusError, MessageError, ConfigError, OSError, ValueError) as exc:
                log.error("training for %s failed: %s", req.request_id, exc)
                result = TrainResult(request_id=req.request_id, ok=False, reason=str(exc)[:2000])
            self.bus.put(self.bus.keys.train_result(req.request_id), result)
            self.telemetry.state("idle" if result.ok else f"failed {req.request_id}")
            if self.cfg.auto_train_every:
                seen, last_check = sum(self.sync_episodes().values()), time.monotonic()
            return {"state": "idle"}

        serve(
            self.bus,
            stop,
            step,
            heartbeat=self.hb,
            on_stop=(self.group.close, self.telemetry.close),
        )

    def _auto_request(self, seen: int) -> TrainRequest | None:
        if sum(self.sync_episodes().values()) - seen < self.cfg.auto_train_every:
            return None
        rnd = self.latest.round + 1 if self.latest else 0
        return TrainRequest(request_id=f"auto-{time.time_ns():x}", policy=self.policy, round=rnd)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil learner", description=__doc__.split("\n\n")[0])
    p.add_argument("--work-dir", help="episode cache and training runs")
    p.add_argument("--id", dest="node_id", help="learner id")
    p.add_argument(
        "--variant",
        default="",
        choices=("", "b"),
        help="train the config's algorithm B ([policy_b], [train_b]: learner.variants)",
    )
    add_bus_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(
        "learner",
        args.verbose,
        lambda stop: _serve(args, stop),
        exits=(Exit((BusError, ConfigError, MessageError, OSError)),),
        shutdown_grace_s=SHUTDOWN_GRACE_S,
    )


def _serve(args: argparse.Namespace, stop: threading.Event) -> int | None:
    resolved = resolve(args)
    if not resolved.toml_files:
        raise ConfigError("give the experiment with --config FILE.toml ([policy] [train] [data])")
    data = dict(resolved.data)
    cfg = cfglib.load(LearnerConfig, data, "learner")
    cfg = replace(cfg, **{k: v for k in ("work_dir", "node_id") if (v := getattr(args, k))})
    experiment = load_experiment(experiment_tables(data, args.variant))
    dist = join(experiment)  # under torchrun: rank 0 serves, the others follow it
    if not dist.main:
        return follow(dist, Path(cfg.work_dir) / f"rank-{dist.rank}")
    with Bus(resolved.bus, "learner", cfg.node_id) as bus:
        novelty = cfglib.load(NoveltyConfig, data, "novelty") if "novelty" in data else None
        learner = Learner(bus, cfg, experiment, novelty, Group(dist))
        print(
            f"autoil learner {cfg.node_id} serving policy {learner.policy!r}"
            + (f" on {dist.world} torchrun ranks" if dist.active else ""),
            flush=True,
        )
        learner.serve(stop)
    return None


if __name__ == "__main__":
    sys.exit(main())
