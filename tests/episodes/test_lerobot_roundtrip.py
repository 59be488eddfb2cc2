"""autoil store -> LeRobot dataset -> autoil store, through the commands a user runs.

``autoil episodes export --format lerobot`` then ``import --format lerobot``: arrays, states,
times, metadata, tags and initial states come back exactly, camera frames within the video
codec's tolerance; the per-episode columns keep the metadata filterable; a foreign dataset is
checked against the target cell. The same dataset is then loaded by lerobot's own
``LeRobotDataset`` where a Python with lerobot is available (AUTOIL_LEROBOT_PYTHON; see
docs/formats.md for why lerobot cannot live in autoil's venv), and skipped with that reason here.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from autoil.commands.episodes_cmd import main as episodes_main
from autoil.formats.lerobot_format import LeEpisode, write_dataset
from bus import codec
from bus.messages import Tag
from episodes.format import read_episode, write_episode
from episodes.synthetic import synthetic_episode
from replay_store.config import Layout
from replay_store.index import Index
from replay_store.rebuild import TagLog, index_episode_file

N = 12
LOADER = Path(__file__).with_name("lerobot_loader_check.py")


def _frames(n: int, shift: int, hw=(48, 48)) -> np.ndarray:
    """Smooth moving gradients (what a codec keeps well; noise would not say much)."""
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]]
    return np.stack(
        [
            np.stack(
                [(x * 5 + 4 * t + shift) % 256, (y * 5 + shift) % 256, (x + y + 2 * t) % 256], -1
            )
            for t in range(n)
        ]
    ).astype(np.uint8)


def _episode(i: int, source: str, round_: int, success: bool):
    ep = synthetic_episode(
        f"ep-{i}",
        N + i,
        seed=i,
        source=source,
        round=round_,
        images=("agentview_image",),
        image_hw=(48, 48),
    )
    obs = dict(ep.steps.obs, agentview_image=_frames(N + i, 30 * i))
    return replace(ep, meta=replace(ep.meta, env_success=success), steps=replace(ep.steps, obs=obs))


@pytest.fixture()
def store(tmp_path):
    """A store root: a human demo, a successful and a failed autonomous episode (round 1)."""
    layout = Layout(tmp_path / "store")
    layout.make_dirs()
    eps = [
        _episode(0, "human", 0, True),
        _episode(1, "autonomous", 1, True),
        _episode(2, "autonomous", 1, False),
    ]
    with Index(layout.index_path) as index:
        for k, ep in enumerate(eps):
            path = layout.episode(ep.meta.task, ep.meta.episode_id)
            write_episode(path, ep)
            index_episode_file(layout, index, path, 1_000 + k)
        log = TagLog(layout.tags_log)
        for ep in eps[1:]:
            tag = Tag(
                episode_id=ep.meta.episode_id,
                score=0.9 if ep.meta.env_success else 0.1,
                label="success" if ep.meta.env_success else "failure",
                detector="env",
                t_unix_ns=42,
            )
            log.append(tag, 43)
            index.add_tag(tag, 43)
    return layout.root, eps


def _cli(capsys, *argv):
    rc = episodes_main(list(argv))
    out = capsys.readouterr()
    return rc, (json.loads(out.out) if rc == 0 else None), out.err


def test_round_trip_is_exact_but_for_the_video(store, tmp_path, capsys):
    root, eps = store
    data = tmp_path / "dataset"
    rc, summary, err = _cli(
        capsys, "export", "--format", "lerobot", "--root", str(root), "--out", str(data)
    )
    assert rc == 0, err
    assert summary["episodes"] == 3 and summary["frames"] == sum(e.meta.n_steps for e in eps)
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["features"]["observation.images.agentview"]["dtype"] == "video"
    assert info["features"]["observation.state"]["shape"] == [9]
    assert (data / "meta" / "stats.json").exists()
    back = tmp_path / "back"
    rc, summary, err = _cli(
        capsys, "import", "--format", "lerobot", str(data), "--root", str(back), "--no-sim"
    )
    assert rc == 0 and summary["imported"] == 3 and summary["tags"] == 2, err
    for ep in eps:
        got = read_episode(back / "episodes" / "Lift" / f"{ep.meta.episode_id}.mcap")
        assert got.meta == ep.meta
        assert codec.encode(got.initial_state) == codec.encode(ep.initial_state)
        a, b = got.steps, ep.steps
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_array_equal(a.actions, b.actions.astype(a.actions.dtype))
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        assert sorted(a.obs) == sorted(b.obs)
        for key in b.obs:
            assert a.obs[key].dtype == b.obs[key].dtype and a.obs[key].shape == b.obs[key].shape
            if key.endswith("_image"):
                err_px = np.abs(a.obs[key].astype(int) - b.obs[key].astype(int)).mean()
                assert err_px < 8, f"{key}: mean abs error {err_px:.2f} of 255"
            else:
                np.testing.assert_array_equal(a.obs[key], b.obs[key])
    with Index(back / "index.sqlite") as index:
        assert [t["label"] for t in index.tags("ep-2")] == ["failure"]
    rc, summary, _ = _cli(
        capsys, "import", "--format", "lerobot", str(data), "--root", str(back), "--no-sim"
    )
    assert summary["already_there"] == ["ep-0", "ep-1", "ep-2"]


def test_filters_and_per_episode_columns(store, tmp_path, capsys):
    root, _ = store
    data = tmp_path / "ok"
    rc, summary, err = _cli(
        capsys,
        "export",
        "--format",
        "lerobot",
        "--root",
        str(root),
        "--out",
        str(data),
        "--source",
        "autonomous",
        "--label",
        "success",
    )
    assert rc == 0 and summary["episodes"] == 1, err
    table = pq.read_table(next((data / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    row = table[0]
    assert (
        row["autoil/episode_id"],
        row["autoil/source"],
        row["autoil/round"],
        row["autoil/label"],
        row["autoil/env_success"],
    ) == ("ep-1", "autonomous", 1, "success", True)
    assert row["tasks"] == ["lift the cube"]
    rc, _, err = _cli(
        capsys, "export", "--format", "lerobot", "--root", str(root), "--out", str(data)
    )
    assert rc == 2 and "exists" in err


def _foreign(tmp_path, action_dim=7, state_dim=9) -> Path:
    """A dataset as another lab's LeRobot pipeline leaves it: no autoil columns or features."""
    rng = np.random.default_rng(0)
    eps = [
        LeEpisode(
            task="lift the cube",
            arrays={
                "action": rng.uniform(-1, 1, (10, action_dim)).astype(np.float32),
                "observation.state": rng.standard_normal((10, state_dim)).astype(np.float32),
            },
            videos={"observation.images.agentview": _frames(10, 0, (84, 84))},
        )
        for _ in range(2)
    ]
    out = tmp_path / f"foreign-{action_dim}-{state_dim}"
    write_dataset(out, eps, fps=20, robot_type="panda")
    return out


def test_a_foreign_dataset_is_checked_against_the_cell(tmp_path, capsys):
    ok = _foreign(tmp_path)
    root = tmp_path / "store"
    rc, summary, err = _cli(
        capsys, "import", "--format", "lerobot", str(ok), "--root", str(root), "--task", "Lift"
    )
    assert rc == 0 and summary["imported"] == 2 and summary["checked_against_cell"], err
    ep = read_episode(next((root / "episodes" / "Lift").glob("*.mcap")))
    assert ep.meta.source == "human" and ep.meta.task == "Lift" and ep.meta.n_steps == 10
    assert ep.steps.obs["robot0_eef_quat"].shape == (10, 4)
    assert ep.steps.obs["agentview_image"].shape == (10, 84, 84, 3)
    for action_dim, state_dim, want in (
        (14, 9, "actions have 14 dims, the cell takes 7"),
        (7, 11, "'observation.state' has 11 dims"),
    ):
        bad = _foreign(tmp_path, action_dim, state_dim)
        rc, _, err = _cli(
            capsys,
            "import",
            "--format",
            "lerobot",
            str(bad),
            "--root",
            str(tmp_path / "other"),
            "--task",
            "Lift",
        )
        assert rc == 2 and want in err, err
        assert not (tmp_path / "other" / "episodes").exists() or not list(
            (tmp_path / "other").rglob("*.mcap")
        )
    rc, _, err = _cli(
        capsys, "import", "--format", "lerobot", str(ok), "--root", str(tmp_path / "x")
    )
    assert rc == 2 and "--task" in err


SIDE_VENV = Path(__file__).resolve().parents[2] / ".venv-lerobot" / "bin" / "python"


def _lerobot_python() -> str | None:
    """AUTOIL_LEROBOT_PYTHON, else the side venv of ``make lerobot-venv`` when it exists."""
    chosen = os.environ.get("AUTOIL_LEROBOT_PYTHON")
    return chosen or (str(SIDE_VENV) if SIDE_VENV.exists() else None)


@pytest.mark.skipif(
    _lerobot_python() is None,
    reason=(
        "no Python with lerobot: lerobot 0.4.4 cannot share autoil's venv (it needs torch<2.11; "
        "the CUDA torchvision 0.28 the registry serves for torch 2.13 does not load beside its CPU "
        "build); `make lerobot-venv` builds a side venv for it (~8 GB, ~5 min), or set "
        'AUTOIL_LEROBOT_PYTHON (docs/formats.md, "LeRobot")'
    ),
)
def test_lerobots_own_loader_reads_the_export(store, tmp_path, capsys):
    root, eps = store
    data = tmp_path / "dataset"
    rc, _, err = _cli(
        capsys, "export", "--format", "lerobot", "--root", str(root), "--out", str(data)
    )
    assert rc == 0, err
    proc = subprocess.run(
        [_lerobot_python(), str(LOADER), str(data)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["num_episodes"] == 3 and got["num_frames"] == sum(e.meta.n_steps for e in eps)
    assert got["frame_shapes"]["observation.images.agentview"] == [3, 48, 48]
    assert {"action", "observation.state", "observation.images.agentview"} <= set(got["stats_keys"])
    assert got["columns"]["autoil/source"] == ["human", "autonomous", "autonomous"]
    assert got["columns"]["autoil/label"] == [None, "success", "failure"]
    for ep, first in zip(eps, got["first_frames"]):  # lerobot decoded our frames, not others
        np.testing.assert_allclose(first["action"], ep.steps.actions[0], rtol=1e-6)
        mean = ep.steps.obs["agentview_image"][0].mean() / 255
        assert abs(first["image_means"]["observation.images.agentview"] - mean) < 0.02


@pytest.mark.skipif(_lerobot_python() is None, reason="no Python with lerobot (see above)")
def test_a_dataset_lerobot_wrote_imports(tmp_path, capsys):
    data = tmp_path / "lab"
    proc = subprocess.run(
        [_lerobot_python(), str(LOADER.with_name("lerobot_writer_check.py")), str(data)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    wrote = json.loads(proc.stdout.strip().splitlines()[-1])
    rc, summary, err = _cli(
        capsys,
        "import",
        "--format",
        "lerobot",
        str(data),
        "--root",
        str(tmp_path / "store"),
        "--task",
        "Lift",
    )
    assert rc == 0 and summary["imported"] == 2 and summary["checked_against_cell"], err
    eps = sorted(
        (read_episode(p) for p in (tmp_path / "store").rglob("*.mcap")),
        key=lambda e: e.meta.n_steps,
    )
    assert [e.meta.n_steps for e in eps] == [15, 20]
    for ep, first in zip(eps, wrote["first_actions"]):
        np.testing.assert_allclose(ep.steps.actions[0], first, rtol=1e-6)
        assert ep.meta.source == "human" and ep.steps.obs["agentview_image"].shape[1:] == (
            84,
            84,
            3,
        )
        assert ep.steps.obs["robot0_gripper_qpos"].shape == (ep.meta.n_steps, 2)
