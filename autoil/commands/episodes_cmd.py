"""``autoil episodes``: tools over episode files and a store root (no bus needed).

This table lives in ``autoil/`` because its subcommands come from several packages (the store's
index tools, the actors' replay check, the robomimic import/export), and no service package may
import another.

Subcommands come from :data:`SUBCOMMANDS`, a table of ``(name, "module:function", help)``; the
module is imported only when its subcommand runs, and ``function(argv) -> int`` parses its own
arguments (``prog`` = ``autoil episodes NAME``). Adding a subcommand implemented elsewhere is one
more tuple.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: tuple[tuple[str, str, str], ...] = (
    ("list", "replay_store.commands:list_main", "one line (or JSON object) per episode"),
    ("show", "replay_store.commands:show_main", "an episode's metadata, tags, steps, shapes"),
    ("verify", "replay_store.commands:verify_main", "check files against the index (exit 1)"),
    ("reindex", "replay_store.commands:reindex_main", "rebuild the index from the files"),
    (
        "replay",
        "actors.replay_check:main",
        "replay episode files from their initial states; --check the states match",
    ),
    (
        "export",
        "autoil.commands.formats_cmd:export_main",
        "episodes -> robomimic HDF5, a LeRobot dataset or Foxglove-viewable MCAP (--format)",
    ),
    (
        "import",
        "autoil.commands.formats_cmd:import_main",
        "robomimic HDF5, a LeRobot dataset or a folder of episode files -> a store (--format)",
    ),
)


def build_parser() -> argparse.ArgumentParser:
    width = max(len(n) for n, _, _ in SUBCOMMANDS)
    epilog = "subcommands:\n" + "\n".join(f"  {n:<{width}}  {h}" for n, _, h in SUBCOMMANDS)
    p = argparse.ArgumentParser(
        prog="autoil episodes",
        description=__doc__.split("\n\n")[0],
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("subcommand", choices=[n for n, _, _ in SUBCOMMANDS], metavar="SUBCOMMAND")
    p.add_argument("args", nargs=argparse.REMAINDER, help="its options (SUBCOMMAND --help)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    target = {name: t for name, t, _ in SUBCOMMANDS}[args.subcommand]
    module, _, function = target.partition(":")
    run = getattr(importlib.import_module(module), function or "main")
    return int(run(list(args.args)) or 0)
