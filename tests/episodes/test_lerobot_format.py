"""LeRobot v3.0 writer/reader (autoil.formats.lerobot_format): round trips, the layout and schemas
lerobot 0.4.4's loader reads, stats, and errors. Videos are lossy (AV1, yuv420p): a decoded frame
must be within a mean absolute error of 6 (0-255) of its source and closer to it than to any other
frame of the episode, which pins the timestamps frame by frame."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from autoil.formats import lerobot_format as lf
from autoil.formats.lerobot_format import LeEpisode, LeRobotFormatError, write_dataset
from autoil.formats.lerobot_read import read_dataset

FPS = 10
CAM, WRIST = "observation.images.agentview", "observation.images.wrist"
STAT_KEYS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
VIDEO_MAE = 6.0


def moving(n: int, size: int, seed: int) -> np.ndarray:
    """Smooth colour gradients, a bright bar moving 2 px a frame and the frame number in binary
    (dark 4x4 blocks along the bottom edge): every frame of an episode looks different."""
    yy, xx = np.mgrid[0:size, 0:size]
    frames = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        frames[i, ..., 0] = 40 + xx * 150 // size
        frames[i, ..., 1] = 60 + yy * 120 // size
        frames[i, ..., 2] = 90 + 15 * seed
        bar = (2 * i) % (size - 6)
        frames[i, :, bar : bar + 6] = 235
        for bit in range(5):
            if i >> bit & 1:
                frames[i, -4:, 6 * bit : 6 * bit + 4] = 10
    return frames


def episodes() -> list[LeEpisode]:
    rng = np.random.default_rng(7)
    out = []
    for i, n in enumerate((12, 30, 17)):
        out.append(
            LeEpisode(
                task=("lift the cube", "stack the cubes")[i % 2],
                arrays={
                    "action": rng.normal(size=(n, 7)).astype(np.float32),
                    "observation.state": rng.normal(size=(n, 9)),
                    "next.reward": rng.random((n, 1)).astype(np.float32),
                    "next.done": np.arange(n)[:, None] == n - 1,
                    "autoil.t_ns": np.arange(n, dtype=np.int64)[:, None] * 100_000_000,
                },
                videos={CAM: moving(n, 84, i), WRIST: moving(n, 32, i)},
                columns={
                    "autoil/source": "human",
                    "autoil/round": i + 1,
                    "autoil/env_success": i != 1,
                    "autoil/seed": None if i == 1 else 40 + i,
                    "autoil/label": None,
                    "autoil/operator_s": 1.5 * i,
                },
            )
        )
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, list[LeEpisode]]:
    eps = episodes()
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    info = write_dataset(
        out, eps, fps=FPS, robot_type="panda", names={"action": [f"a{i}" for i in range(7)]}
    )
    return out, info, eps


def test_round_trip(written: tuple[Path, dict, list[LeEpisode]]) -> None:
    out, info, eps = written
    read_info, back = read_dataset(out)
    assert read_info == info == json.loads((out / "meta/info.json").read_text())
    assert len(back) == len(eps)
    for src, got in zip(eps, back):
        assert got.task == src.task
        assert got.columns == src.columns
        assert all(type(got.columns[k]) is type(v) for k, v in src.columns.items())
        assert sorted(got.arrays) == sorted(src.arrays)
        for key, x in src.arrays.items():
            assert got.arrays[key].dtype == x.dtype and np.array_equal(got.arrays[key], x), key
        assert sorted(got.videos) == sorted(src.videos)
        for key, frames in src.videos.items():
            dec = got.videos[key]
            assert dec.shape == frames.shape and dec.dtype == np.uint8
            err = np.abs(dec[:, None].astype(int) - frames[None].astype(int)).mean(axis=(2, 3, 4))
            assert err.diagonal().max() < VIDEO_MAE, (key, err.diagonal())
            assert (err.argmin(axis=1) == np.arange(len(frames))).all(), key
    _, lazy = read_dataset(out, decode_videos=False)
    assert all(ep.videos == {} for ep in lazy) and lazy[1].columns == eps[1].columns


def test_info_json(written: tuple[Path, dict, list[LeEpisode]]) -> None:
    out, info, eps = written
    assert list(info) == [
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    ]
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "panda"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 59, 2)
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (
        1000,
        100,
        200,
    )
    assert info["fps"] == FPS and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    ft = info["features"]
    assert list(ft)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert ft["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    assert ft["index"] == {"dtype": "int64", "shape": [1], "names": None}
    assert ft["action"] == {"dtype": "float32", "shape": [7], "names": [f"a{i}" for i in range(7)]}
    assert ft["observation.state"] == {"dtype": "float64", "shape": [9], "names": None}
    assert ft["next.done"]["dtype"] == "bool" and ft["next.reward"]["shape"] == [1]
    for key, size in ((CAM, 84), (WRIST, 32)):
        assert ft[key]["dtype"] == "video" and ft[key]["shape"] == [size, size, 3]
        assert ft[key]["names"] == ["height", "width", "channels"]
        assert ft[key]["info"] == {
            "video.height": size,
            "video.width": size,
            "video.codec": "av1",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": FPS,
            "video.channels": 3,
            "has_audio": False,
        }
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        f"videos/{CAM}/chunk-000/file-000.mp4",
        f"videos/{WRIST}/chunk-000/file-000.mp4",
    ]
    assert not out.with_name(out.name + ".partial").exists()


def test_parquet_schemas(written: tuple[Path, dict, list[LeEpisode]]) -> None:
    out, info, eps = written
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    expect_list = {"action": (pa.float32(), 7), "observation.state": (pa.float64(), 9)}
    expect_scalar = {
        "next.reward": pa.float32(),
        "next.done": pa.bool_(),
        "autoil.t_ns": pa.int64(),
        "timestamp": pa.float32(),
        "frame_index": pa.int64(),
        "episode_index": pa.int64(),
        "index": pa.int64(),
        "task_index": pa.int64(),
    }
    assert sorted(data.column_names) == sorted([*expect_list, *expect_scalar])
    for key, (value, size) in expect_list.items():  # datasets' Sequence(length=d): fixed size
        t = data.schema.field(key).type
        assert pa.types.is_fixed_size_list(t) and t.value_type == value and t.list_size == size
    for key, t in expect_scalar.items():
        assert data.schema.field(key).type == t, key
    lengths = [12, 30, 17]
    assert data["index"].to_pylist() == list(range(59))
    assert data["frame_index"].to_pylist() == [i for n in lengths for i in range(n)]
    assert np.array_equal(
        data["timestamp"].to_numpy(), (data["frame_index"].to_numpy() / FPS).astype(np.float32)
    )
    assert data["task_index"].to_pylist() == [0] * 12 + [1] * 30 + [0] * 17

    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "__index_level_0__"]
    assert tasks.to_pylist() == [
        {"task_index": 0, "__index_level_0__": "lift the cube"},
        {"task_index": 1, "__index_level_0__": "stack the cubes"},
    ]
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["__index_level_0__"]  # read back as the index

    meta = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    types = {f.name: f.type for f in meta.schema}
    for key in (
        "episode_index",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
        f"videos/{CAM}/chunk_index",
        f"videos/{CAM}/file_index",
    ):
        assert types[key] == pa.int64(), key
    assert types["tasks"] == pa.list_(pa.string()) or pa.types.is_list(types["tasks"])
    assert types[f"videos/{WRIST}/from_timestamp"] == pa.float64()
    assert types["autoil/seed"] == pa.int64() and types["autoil/label"] == pa.null()
    assert types["autoil/env_success"] == pa.bool_() and types["autoil/source"] == pa.string()
    rows = meta.to_pylist()
    assert [r["tasks"] for r in rows] == [["lift the cube"], ["stack the cubes"], ["lift the cube"]]
    ends = np.cumsum([0, *lengths])
    assert [r["dataset_from_index"] for r in rows] == ends[:-1].tolist()
    assert [r["dataset_to_index"] for r in rows] == ends[1:].tolist()
    for key in (CAM, WRIST):  # contiguous spans of the one mp4, n/fps each
        assert [r[f"videos/{key}/from_timestamp"] for r in rows] == pytest.approx(ends[:-1] / FPS)
        assert [r[f"videos/{key}/to_timestamp"] for r in rows] == pytest.approx(ends[1:] / FPS)
        assert {r[f"videos/{key}/chunk_index"] for r in rows} == {0}


def test_stats(written: tuple[Path, dict, list[LeEpisode]]) -> None:
    out, info, eps = written
    stats = json.loads((out / "meta/stats.json").read_text())
    assert sorted(stats) == sorted(info["features"])
    meta = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    for key, ft in info["features"].items():
        assert list(stats[key]) == STAT_KEYS, key
        for stat in STAT_KEYS:
            assert f"stats/{key}/{stat}" in meta.column_names
        shape = (3, 1, 1) if ft["dtype"] == "video" else tuple(ft["shape"])
        for stat in STAT_KEYS:
            want = (1,) if stat == "count" else shape
            assert np.array(stats[key][stat]).shape == want, (key, stat)
            per_ep = meta[f"stats/{key}/{stat}"].to_pylist()
            assert all(np.array(v).shape == want for v in per_ep), (key, stat)
    action = np.concatenate([ep.arrays["action"] for ep in eps]).astype(np.float64)
    a = {k: np.array(v) for k, v in stats["action"].items()}
    assert a["count"].tolist() == [59]
    assert np.allclose(a["min"], action.min(0)) and np.allclose(a["max"], action.max(0))
    assert np.allclose(a["mean"], action.mean(0), atol=1e-6)
    assert np.allclose(a["std"], action.std(0), atol=1e-5)
    assert (a["q01"] <= a["q50"]).all() and (a["q50"] <= a["q99"]).all()
    assert stats["frame_index"]["max"] == [29] and stats["index"]["max"] == [58]
    cam = {k: np.array(v) for k, v in stats[CAM].items()}
    assert cam["count"].tolist() == [12 + 30 + 17]  # all frames are sampled below 100 a episode
    pixels = np.concatenate([ep.videos[CAM] for ep in eps]).reshape(-1, 3) / 255.0
    assert np.allclose(cam["min"].ravel(), pixels.min(0)) and np.allclose(
        cam["max"].ravel(), pixels.max(0)
    )
    assert np.allclose(cam["mean"].ravel(), pixels.mean(0)) and np.allclose(
        cam["std"].ravel(), pixels.std(0)
    )


def test_stats_match_lerobot_for_one_batch() -> None:
    """Values printed by lerobot 0.4.4's get_feature_stats(x, axis=0, keepdims=False)."""
    x = np.array([[0.0, 10.0], [1.0, 20.0], [2.0, 30.0], [3.0, 40.0]], np.float32)
    ref = {
        "min": [0.0, 10.0],
        "max": [3.0, 40.0],
        "mean": [1.5, 25.0],
        "std": [1.1180340051651, 11.180339813232422],
        "count": [4],
        "q01": [-1.000000013351432e-10, 10.0],
        "q10": [-1.000000013351432e-10, 10.0],
        "q50": [1.0002000331878662, 20.001998901367188],
        "q90": [2.999760055541992, 39.99759979248047],
        "q99": [2.999976005554199, 39.99975997924805],
    }
    st = lf._stats(x)
    assert list(st) == STAT_KEYS
    for key, want in ref.items():
        assert st[key].tolist() == pytest.approx(want, rel=1e-12, abs=1e-15), key
    one = lf._stats(x[:1])  # one sample: numpy std, quantiles = the mean
    assert one["std"].tolist() == [0.0, 0.0] and one["q99"].tolist() == [0.0, 10.0]


def test_errors(tmp_path: Path, written: tuple[Path, dict, list[LeEpisode]]) -> None:
    out, _, _ = written
    with pytest.raises(LeRobotFormatError, match="already exists"):
        write_dataset(out, episodes(), fps=FPS)
    eps = episodes()
    eps[2].arrays["action"] = eps[2].arrays["action"][:, :6]
    with pytest.raises(LeRobotFormatError, match=r"episode 2 feature 'action'"):
        write_dataset(tmp_path / "a", eps, fps=FPS)
    eps = episodes()
    eps[1] = LeEpisode(
        "empty",
        {k: v[:0] for k, v in eps[1].arrays.items()},
        {k: v[:0] for k, v in eps[1].videos.items()},
        eps[1].columns,
    )
    with pytest.raises(LeRobotFormatError, match=r"episode 1 is empty"):
        write_dataset(tmp_path / "b", eps, fps=FPS)
    eps = episodes()
    eps[0].columns["autoil/round"] = "one"
    with pytest.raises(LeRobotFormatError, match=r"column 'autoil/round'"):
        write_dataset(tmp_path / "c", eps, fps=FPS)
    assert not any(tmp_path.iterdir())

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    info = json.loads((copy / "meta/info.json").read_text())
    (copy / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(LeRobotFormatError, match=r"codebase_version 'v2.1'"):
        read_dataset(copy)
    (copy / "meta/info.json").write_text(json.dumps({**info, "total_frames": 60}))
    with pytest.raises(LeRobotFormatError, match="total_frames"):
        read_dataset(copy)
    (copy / "meta/info.json").write_text(json.dumps(info))
    (copy / f"videos/{WRIST}/chunk-000/file-000.mp4").unlink()
    read_dataset(copy, decode_videos=False)
    with pytest.raises(LeRobotFormatError, match=r"missing videos/observation\.images\.wrist"):
        read_dataset(copy)
    (copy / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(LeRobotFormatError, match=r"missing data/chunk-000/file-000\.parquet"):
        read_dataset(copy)


def test_failed_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full_disk(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(lf, "_write_json", full_disk)  # after the videos and parquet files
    out = tmp_path / "ds"
    with pytest.raises(OSError, match="No space left"):
        write_dataset(out, episodes()[:1], fps=FPS)
    assert list(tmp_path.iterdir()) == []
