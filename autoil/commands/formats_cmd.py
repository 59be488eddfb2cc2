"""``autoil episodes export|import --format F``: one entry point, one module per format.

The ``--format`` value picks the module (imported only then), which parses all the arguments
itself (``autoil episodes export --format lerobot --help`` shows that format's options).
"""

from __future__ import annotations

import argparse
import importlib
import sys

EXPORTS: dict[str, tuple[str, str]] = {
    "robomimic": ("autoil.formats.robomimic_export:main", "one robomimic HDF5 file (FILE.hdf5)"),
    "lerobot": (
        "autoil.formats.lerobot_cmd:export_main",
        "a LeRobot dataset directory (v3.0 layout)",
    ),
    "foxglove": ("autoil.formats.foxglove_export:main", "one Foxglove-viewable MCAP per episode"),
}
IMPORTS: dict[str, tuple[str, str]] = {
    "robomimic": (
        "autoil.formats.robomimic_import:main",
        "a robomimic HDF5 file (demos as episodes)",
    ),
    "lerobot": (
        "autoil.formats.lerobot_cmd:import_main",
        "a LeRobot dataset directory (v3.0 layout)",
    ),
    "mcap": ("autoil.formats.mcap_import:main", "a folder of autoil episode files -> a store root"),
}


def _dispatch(verb: str, table: dict[str, tuple[str, str]], argv: list[str]) -> int:
    peek = argparse.ArgumentParser(add_help=False)
    peek.add_argument("--format")
    known, _ = peek.parse_known_args(argv)
    if known.format is not None and known.format not in table:
        print(
            f"autoil episodes {verb}: unknown --format {known.format!r} (formats: "
            f"{', '.join(table)})",
            file=sys.stderr,
        )
        return 2
    if known.format is None:
        width = max(map(len, table))
        lines = "\n".join(f"  --format {n:<{width}}  {h}" for n, (_, h) in table.items())
        print(
            f"usage: autoil episodes {verb} --format FORMAT ...\n\nformats:\n{lines}\n\n"
            f"autoil episodes {verb} --format FORMAT --help shows its options",
            file=sys.stdout if {"-h", "--help"} & set(argv) else sys.stderr,
        )
        return 0 if {"-h", "--help"} & set(argv) else 2
    module, _, function = table[known.format][0].partition(":")
    return int(getattr(importlib.import_module(module), function)(argv) or 0)


def export_main(argv: list[str]) -> int:
    return _dispatch("export", EXPORTS, argv)


def import_main(argv: list[str]) -> int:
    return _dispatch("import", IMPORTS, argv)
