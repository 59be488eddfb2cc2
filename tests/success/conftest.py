"""Fixtures: a small fleet of real robosuite Lift episodes (made once, cached), as a store root.

The episodes come from ``autoil demo`` (scripted operator, quality 0.3, a 100-step horizon that
cuts the slower demonstrations short, agentview 64x64): seed 500 gives 2 successes and 2
failures. They are made once per test session (about 50 s of CPU); ``$AUTOIL_SUCCESS_DATA`` names a
folder to keep them in across sessions instead (for working on the success tests alone).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from actors import demo
from episodes.format import read_meta
from replay_store.rebuild import reindex
from tests.replay_store.conftest import store_factory  # noqa: F401 - the in-process store

N_EPISODES = 4


def lift_episodes(cache: Path) -> list[Path]:
    files = sorted(cache.glob("*.mcap"))
    if len(files) < N_EPISODES:
        shutil.rmtree(cache, ignore_errors=True)
        # in this process (``autoil demo``'s own entry point): a fresh process would add ~10 CPU-s
        # of imports and mesh compiling
        code = demo.main(
            [
                "--env",
                "Lift",
                "--episodes",
                str(N_EPISODES),
                "--out",
                str(cache),
                "--quality",
                "0.3",
                "--seed",
                "500",
                "--cell",
                "cell-t",
                "--max-steps",
                "100",
                "--cameras",
                "agentview",
                "--image-size",
                "64",
                "64",
            ]
        )
        assert code == 0, "autoil demo failed making the success tests' episodes"
        files = sorted(cache.glob("*.mcap"))
    return files[:N_EPISODES]


@pytest.fixture(scope="session")
def lift_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    keep = os.environ.get("AUTOIL_SUCCESS_DATA")
    files = lift_episodes(Path(keep) if keep else tmp_path_factory.mktemp("lift-episodes"))
    truths = {read_meta(p).env_success for p in files}
    assert truths == {True, False}, "the cached fleet needs successes and failures"
    return files


def make_root(root: Path, files: list[Path]) -> Path:
    """A store root holding ``files`` (copied into episodes/<task>/) with a rebuilt index."""
    for path in files:
        meta = read_meta(path)
        dest = root / "episodes" / meta.task / f"{meta.episode_id}.mcap"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, dest)
    reindex(root)
    return root


@pytest.fixture
def lift_root(tmp_path: Path, lift_files: list[Path]) -> Path:
    return make_root(tmp_path / "store", lift_files)
