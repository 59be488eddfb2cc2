"""``autoil run``: the whole recipe on one config, with a report.

    autoil run configs/lift_smoke.toml --out runs/smoke            # everything on this machine
    autoil run configs/lift_smoke.toml --out runs/smoke --resume   # after a crash or Ctrl-C
    autoil run configs/lift.toml --out runs/lift --connect tcp/ROUTER:7447   # a running fleet

Embedded (default): the store, success service and learner start as local processes on a
loopback Zenoh peer network (multicast scouting off); the run's cells and a reset service per
collection stage start and stop as the stages need them. ``--connect``: store, success and
learner already run on the fleet (``deploy/README.md``); only the cells and reset services run
here. The stages and what each produces: :mod:`autoil.recipe`; the report's schema:
:mod:`autoil.results.report`. Output: ``DIR/report.json``, ``DIR/report.md``, ``DIR/*.png``,
``DIR/state.json`` (finished stages), ``DIR/store/`` (embedded store), ``DIR/logs/``.
Exit status: 0 done, 2 bad config or arguments, 3 a stage could not proceed (the message says
what to do; ``--resume`` continues after the last finished stage).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bus.errors import BusError, ConfigError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil run", description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path, help="recipe TOML ([recipe] [policy] [train] [data] ...)")
    p.add_argument("--out", type=Path, help="run directory (default runs/<recipe.name>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--connect",
        "-e",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="use the services of a running fleet at ENDPOINT (e.g. its router)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        help="Zenoh config for every process (e.g. broker_cfg/lan-secure-client.json5)",
    )
    p.add_argument(
        "--fleet-secrets",
        type=Path,
        metavar="DIR",
        help="with --connect to a secure fleet: per-role client configs made by "
        "broker_cfg/make_fleet_secrets.py --cells N (each local cell cell-K its own "
        "identity client-actor-cell-K, reset service: reset, the conductor: operator)",
    )
    p.add_argument(
        "--checkpoint-public-key",
        type=Path,
        metavar="FILE.pub",
        help="with --connect: the fleet learner's Ed25519 public key; the run's cells "
        "accept only checkpoints it signed (default with --fleet-secrets: "
        "DIR/checkpoint-signing.pub; required on an authenticated fleet)",
    )
    p.add_argument(
        "--fork-from",
        type=Path,
        metavar="SNAPSHOT",
        help="start --out as a copy of another run's first stages (a snapshot left by "
        "--snapshot-after; each of its stages must have this config's inputs); "
        "autoil experiment uses it to run shared stages once",
    )
    p.add_argument(
        "--snapshot-after",
        action="append",
        default=[],
        metavar="STAGE=DIR",
        help="right after STAGE (e.g. eval-0), copy the run to DIR for forks (repeatable)",
    )
    p.add_argument(
        "--cells",
        choices=("local", "fleet"),
        help="where the rollouts run, overriding [recipe] cells: local (the run's own "
        "recipe.actors cells) or fleet (every cell that joins: autoil actor --join); "
        "pass it again with --resume",
    )
    p.add_argument(
        "--telemetry",
        action="store_true",
        help="cells publish live telemetry (watch with autoil viewer --spawn)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from autoil.recipe import Conductor, RecipeError, say

    try:
        from bus import config as cfglib

        if not args.config.is_file():
            raise ConfigError(f"{args.config}: no such config file")
        name = cfglib.read_toml(str(args.config)).get("recipe", {}).get("name", "run")
        out = args.out or Path("runs") / str(name)
        bus_args = ("--config", args.zenoh_config) if args.zenoh_config else ()
        snapshots = {}
        for item in args.snapshot_after:
            stage, sep, folder = item.partition("=")
            if not sep or not stage or not folder:
                raise ConfigError(f"--snapshot-after {item!r}: expected STAGE=DIR")
            snapshots[stage] = Path(folder)
        c = Conductor(
            args.config,
            out,
            resume=args.resume,
            connect=tuple(args.connect),
            telemetry=args.telemetry,
            bus_args=bus_args,
            secrets=args.fleet_secrets,
            public_key=args.checkpoint_public_key,
            fork_from=args.fork_from,
            snapshots=snapshots,
            cells=args.cells,
        )
    except (ConfigError, ValueError, TypeError, OSError) as exc:
        print(f"autoil run: {exc}", file=sys.stderr)
        return 2
    except RecipeError as exc:
        print(f"autoil run: {exc}", file=sys.stderr)
        return 3
    try:
        rep = c.run()
    except KeyboardInterrupt:
        c.close()
        print(
            f"\nautoil run: interrupted; continue with: autoil run {args.config} --out {out} "
            "--resume",
            file=sys.stderr,
        )
        return 130
    except (RecipeError, BusError) as exc:
        print(f"autoil run: {exc}", file=sys.stderr)
        return 3
    for p in rep["policies"]:
        ev = p["evaluation"]
        if ev:
            say(
                f"round {p['round']} {p['version']}: {ev['successes']}/{ev['trials']} = "
                f"{ev['success_rate']:.2f} [{ev['ci95'][0]:.2f}, {ev['ci95'][1]:.2f}] "
                f"({p['data']['human']} human + {p['data']['autonomous']} autonomous episodes)"
            )
    say(f"report: {out / 'report.md'} (and report.json, success_per_round.png, data_per_round.png)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
