"""The ``autoil`` command: one subcommand per service and tool.

Subcommand modules are imported only when chosen, so ``autoil --help`` stays fast and no
service's dependencies load for another's command.
"""

from __future__ import annotations

import importlib
import os
import sys

# libgomp's threads (torch's intra-op pool) spin-wait between parallel regions by default. With
# simulators, a learner and actors sharing a few cores, the spinning burns the cores the others
# need: a small conv net's training step at 2 threads beside one busy process took 35 s of CPU
# instead of 5.8 s with PASSIVE (docs/testing.md). Set before anything imports torch; a value
# the user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

COMMANDS: tuple[tuple[str, str, str], ...] = (
    (
        "run",
        "autoil.commands.run_cmd",
        "run the recipe: demos -> train -> rounds of autonomous data -> report",
    ),
    (
        "experiment",
        "autoil.experiment",
        "a grid of recipe runs (shared stages once) and its tables",
    ),
    ("router", "bus.router", "run a Zenoh router for a multi-machine fleet"),
    ("status", "autoil.commands.status", "list the processes on the bus and their heartbeats"),
    (
        "estop",
        "autoil.commands.estop_cmd",
        "engage a robot cell's e-stop, or release it (operator)",
    ),
    ("store", "replay_store.service", "run the replay store (episodes, tags, checkpoints)"),
    (
        "episodes",
        "autoil.commands.episodes_cmd",
        "list, show, verify and reindex a store's episodes",
    ),
    ("actor", "actors.actor", "run one cell: policy, recording, streaming to the store"),
    (
        "learner",
        "learner.service",
        "the learner service: train on request, store and announce checkpoints",
    ),
    ("demo", "actors.demo", "collect human demonstrations (scripted demonstrator or teleop)"),
    ("train", "learner.train_cli", "train a policy (Diffusion Policy) on a store's episodes"),
    (
        "eval",
        "autoil.commands.eval_cmd",
        "evaluate a checkpoint in simulation: success rate with a 95% CI",
    ),
    ("success", "success.cli", "tag committed episodes; train, audit and watch success detectors"),
    ("label", "success.label_cmd", "label episodes by hand (the human success detector's queue)"),
    (
        "reset",
        "reset_service.service",
        "the reset service: per-cell reset plans, retries, operator escalation",
    ),
    ("operator", "reset_service.operator_cmd", "list open operator requests; mark one resolved"),
    (
        "viewer",
        "autoil.commands.viewer_cmd",
        "bridge the fleet's live telemetry into Rerun (--spawn, --web, --save)",
    ),
    (
        "view",
        "autoil.commands.view_cmd",
        "play one stored episode into Rerun (images, trajectory, actions, tag)",
    ),
    (
        "plot",
        "autoil.commands.plot_cmd",
        "the study's figures as PNGs: initial states, end-effector paths",
    ),
)


def usage() -> str:
    width = max(len(name) for name, _, _ in COMMANDS)
    lines = [
        "usage: autoil COMMAND [options]   (autoil COMMAND --help for its options)",
        "",
        "autoil: autonomous imitation-learning data collection at fleet scale.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {text}" for name, _, text in COMMANDS]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        from importlib.metadata import version

        print(f"autoil {version('autoil')}")
        return 0
    table = {name: module for name, module, _ in COMMANDS}
    module = table.get(argv[0])
    if module is None:
        print(f"autoil: unknown command {argv[0]!r}\n\n{usage()}", file=sys.stderr)
        return 2
    return int(importlib.import_module(module).main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
