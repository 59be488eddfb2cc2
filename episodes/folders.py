"""One rule for every offline episode reader: a store root *or* any folder of episode files.

A **store root** has ``ROOT/episodes/<task>/<id>.mcap`` (plus ``index.sqlite`` and ``tags.jsonl``);
a **folder of episode files** is anything else with ``*.mcap`` files below it, at any depth — what
``autoil demo --out DIR`` or a copy of some files makes. Every command that reads episodes offline
(``autoil train``, ``success audit|train``, ``label``, ``view``, ``plot``,
``episodes list|show|verify|export``) resolves its ``--root`` through :func:`episode_files`, so
both work the same way; a folder's tags live in ``FOLDER/tags.jsonl`` (``autoil label`` writes them
there). To turn a folder into a store root (index, quarantine, a store can serve it), run
``autoil episodes import --format mcap FOLDER --root STORE``.

``.partial`` files (an unfinished write) are never episodes.
"""

from __future__ import annotations

from pathlib import Path

HOW_TO_ADOPT = "autoil episodes import --format mcap FOLDER --root STORE"


class NotEpisodesError(FileNotFoundError):
    """``--root`` is neither a store root nor a folder with episode files."""


def is_store_root(root: Path) -> bool:
    return (Path(root) / "episodes").is_dir()


def check_root(root: str | Path) -> Path:
    """``root`` as a Path; NotEpisodesError when it does not exist or is a folder without one
    episode file (an empty store root is fine). Stops at the first file found."""
    root = Path(root)
    if not root.is_dir():
        raise NotEpisodesError(
            f"{root} is not a directory (want a store root or a folder of episode files)"
        )
    if not is_store_root(root) and not any(p.is_file() for p in root.rglob("*.mcap")):
        raise NotEpisodesError(
            f"{root} is neither a store root (no episodes/ directory) nor a folder of episode "
            "files (no *.mcap below it)"
        )
    return root


def episode_files(root: str | Path) -> list[Path]:
    """Every finished ``*.mcap`` of ``root``, sorted by path: store root ``ROOT/episodes/**``,
    folder everything below it (:func:`check_root` first)."""
    root = check_root(root)
    base = root / "episodes" if is_store_root(root) else root
    return sorted(p for p in base.rglob("*.mcap") if p.is_file())
