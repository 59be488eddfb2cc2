"""``autoil plot`` renders both figures from a store of real robosuite episodes (human demos and
"autonomous" rollouts, a tag overriding the ground truth), and ``autoil view`` plays one of
them into a Rerun file with its images, trajectory, actions and tag."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rerun.chunk import RrdReader

from autoil import cli
from autoil.results.figures import load_samples
from bus.messages import Tag
from success.store_root import StoreRoot
from tests.conftest import REPO
from tests.telemetry.store_builder import build_store


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("plots") / "store"
    ids = build_store(root, 2, 2, cameras=("agentview",), max_steps=40)
    return root, ids


def autoil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "autoil.cli", *args],
        cwd=REPO,
        text=True,
        capture_output=True,
        timeout=120,
    )


def test_both_figures_render_from_a_store(store, tmp_path: Path) -> None:
    root, ids = store
    auto = ids[2:]
    before = {s.group for s in load_samples(root)}
    assert "human" in before
    StoreRoot(root).append_tag(
        Tag(
            episode_id=auto[0],
            label="failure",
            score=0.0,
            detector="human",
            t_unix_ns=time.time_ns(),
        )
    )
    samples = load_samples(root)
    assert sum(s.group == "human" for s in samples) == 2 and len(samples) == 4
    assert sum(s.group == "autonomous failure" for s in samples) >= 1
    assert all(s.object_xy.shape == (2,) and s.eef_path.shape[1] == 3 for s in samples)
    for figure in ("initial-states", "trajectories"):
        out = tmp_path / f"{figure}.png"
        # in this process: ``autoil plot`` is pure matplotlib (a fresh process: ~4 CPU-s of imports)
        assert cli.main(["plot", figure, "--root", str(root), "--out", str(out), "--failures"]) == 0
        img = np.asarray(Image.open(out).convert("RGB"))
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert (img.std(axis=(0, 1)) > 10).all()  # something was drawn, not a blank page


def test_view_plays_an_episode_into_rerun(store, tmp_path: Path) -> None:
    root, ids = store
    rrd = tmp_path / "ep.rrd"
    r = autoil("view", ids[0], "--root", str(root), "--save", str(rrd))
    assert r.returncode == 0, r.stderr[-2000:]
    reader = RrdReader(rrd)
    assert [e.recording_id for e in reader.recordings()] == [f"episode-{ids[0]}"]
    base = f"/episodes/{ids[0]}"
    entities = set(reader.stream().collect().schema().entity_paths())
    for name in ("camera/agentview", "eef_path", "eef", "action", "tag", "meta"):
        assert f"{base}/{name}" in entities, sorted(entities)
    file = next((root / "episodes" / "Lift").glob(f"{ids[1]}.mcap"))
    r = autoil("view", str(file), "--save", str(tmp_path / "file.rrd"))
    assert r.returncode == 0, r.stderr[-2000:]
