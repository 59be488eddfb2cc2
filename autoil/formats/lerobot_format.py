"""LeRobot dataset format, codebase_version "v3.0" (lerobot 0.4.4): the writer (reader:
:mod:`autoil.formats.lerobot_read`).

Written with pyarrow and PyAV since ``lerobot`` cannot be installed beside our torch; a dataset
written here is meant to load with ``LeRobotDataset(repo_id, root=DIR)`` unchanged. Layout::

    meta/info.json                            fps, totals, paths, features (+ the 5 defaults)
    meta/stats.json                           per-feature stats aggregated over episodes
    meta/tasks.parquet                        task_index, task strings as the pandas index
    meta/episodes/chunk-000/file-000.parquet  a row per episode: index ranges, video spans,
                                              stats/<feature>/<stat>, our extra columns
    data/chunk-000/file-000.parquet           a row per frame: 1-D features as fixed_size_list
                                              (shape (1,): scalar), timestamp float32, indices
    videos/<key>/chunk-000/file-000.mp4       every episode of one camera, back to back

Limit: all episodes go into chunk 0 / file 0 of each kind, with no roll-over at
``data_files_size_in_mb`` (100) / ``video_files_size_in_mb`` (200): lerobot's loader does not
enforce them (they steer its writer when appending), but keep a dataset to what one parquet file
and one mp4 per camera hold comfortably (hundreds of MB; all of it is built in memory).

Where we differ from lerobot's writer, and why:
- A camera's episodes are encoded as one stream (pts = frame number in the file, time base
  1/fps), as lerobot's ``convert_image_to_video_dataset`` does, not per episode and then
  concatenated: frame i of an episode is exactly at ``from_timestamp + i/fps``, ``to_timestamp``
  is ``from_timestamp + n/fps``; an episode need not start on a keyframe (gop 2 by default).
- Video ``std`` is computed in float64: lerobot squares uint8 pixels, which wraps (its image std
  comes out wrong, often 0). Keys, shapes ((3,1,1); count (1,)), frame sampling and the 5000-bin
  histogram quantiles are lerobot's; numeric stats match its compute_stats exactly.
- tasks.parquet carries hand-written pandas metadata (no pandas here) so that
  ``pd.read_parquet`` restores the task strings as the index, as lerobot's loader needs.

Encoding speed (libsvtav1 preset 12, crf 30, g 2, 84x84, this 2-core machine): about 1.1 ms a
frame (0.3 s for 300 frames, 1.3 s for 1200) plus ~50 ms start-up per camera.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE, DATA_FILES_SIZE_IN_MB, VIDEO_FILES_SIZE_IN_MB = 1000, 100, 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = {
    name: {"dtype": dtype, "shape": [1], "names": None}
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    )
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s for video frame timestamps
_BINS = 5000
_ARRAY_DTYPES = ("float32", "float64", "int64", "bool")
_OWN_COLUMNS = {
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
}
_OWN_PREFIXES = ("stats/", "videos/", "__index_level_")


class LeRobotFormatError(ValueError):
    """A dataset directory or a write request that this module cannot handle."""


@dataclass
class LeEpisode:
    """One episode: per-step arrays (n, d), camera frames (n, H, W, 3) uint8, one task string and
    extra per-episode scalars stored as meta/episodes columns."""

    task: str
    arrays: dict[str, np.ndarray]
    videos: dict[str, np.ndarray]
    columns: dict[str, str | int | float | bool | None] = field(default_factory=dict)


def _own_column(name: str) -> bool:
    return name in _OWN_COLUMNS or name.startswith(_OWN_PREFIXES)


def _signature(i: int, ep: LeEpisode) -> tuple[int, dict[str, tuple[str, tuple[int, ...]]]]:
    """Steps and {feature: (dtype, per-step shape)} of episode ``i``; LeRobotFormatError if its
    task, arrays or videos are malformed, of different lengths, or empty."""
    if not isinstance(ep.task, str):
        raise LeRobotFormatError(f"episode {i}: task must be a str, got {type(ep.task).__name__}")
    if both := set(ep.arrays) & set(ep.videos):
        raise LeRobotFormatError(f"episode {i}: {sorted(both)} are both arrays and videos")
    sig, lengths = {}, {}
    for key, x in {**ep.arrays, **ep.videos}.items():
        where, is_video = f"episode {i} feature {key!r}", key in ep.videos
        if not isinstance(x, np.ndarray):
            raise LeRobotFormatError(f"{where}: not a numpy array ({type(x).__name__})")
        if is_video and (x.ndim != 4 or x.shape[3] != 3 or x.dtype != np.uint8):
            raise LeRobotFormatError(
                f"{where}: expected (n, H, W, 3) uint8, got {x.dtype} {x.shape}"
            )
        if not is_video and (x.ndim != 2 or x.dtype.name not in _ARRAY_DTYPES):
            raise LeRobotFormatError(
                f"{where}: expected an (n, d) array of one of "
                f"{_ARRAY_DTYPES}, got {x.dtype} {x.shape}"
            )
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            raise LeRobotFormatError(f"{where}: contains NaN or inf")
        sig[key], lengths[key] = ("video" if is_video else x.dtype.name, x.shape[1:]), len(x)
    if not lengths:
        raise LeRobotFormatError(f"episode {i} has neither arrays nor videos")
    if len(set(lengths.values())) > 1:
        raise LeRobotFormatError(f"episode {i}: features have different lengths {lengths}")
    if (n := next(iter(lengths.values()))) == 0:
        raise LeRobotFormatError(f"episode {i} is empty (0 steps)")
    return n, sig


def _features(episodes: Sequence[LeEpisode], names: dict[str, list[str]]) -> tuple[list[int], dict]:
    """Episode lengths and the info.json features (without the defaults) of ``episodes``, which
    must all have the same features; LeRobotFormatError naming the episode and feature if not."""
    if not episodes:
        raise LeRobotFormatError("no episodes to write")
    lengths, sigs = zip(*(_signature(i, ep) for i, ep in enumerate(episodes)))
    for i, sig in enumerate(sigs):
        for key in sorted(set(sig) | set(sigs[0])):
            if sig.get(key) != sigs[0].get(key):
                raise LeRobotFormatError(
                    f"episode {i} feature {key!r} is {sig.get(key, 'missing')} but episode 0 has "
                    f"{sigs[0].get(key, 'no such feature')} (dtype, per-step shape)"
                )
    features: dict[str, dict[str, Any]] = {}
    for key, (dtype, shape) in sigs[0].items():
        if "/" in key or key in DEFAULT_FEATURES:
            raise LeRobotFormatError(f"feature name {key!r} is reserved or contains '/'")
        features[key] = {
            "dtype": dtype,
            "shape": list(shape),
            "names": (["height", "width", "channels"] if dtype == "video" else names.get(key)),
        }
    for key, dim_names in names.items():
        ft = features.get(key, {"dtype": "missing"})
        if ft["dtype"] in ("video", "missing") or len(dim_names) != ft["shape"][0]:
            raise LeRobotFormatError(
                f"names[{key!r}]: {len(dim_names)} names do not fit feature "
                f"{key!r} ({ft['dtype']} {ft.get('shape')})"
            )
    return list(lengths), features


def _column_types(episodes: Sequence[LeEpisode]) -> dict[str, pa.DataType]:
    """One nullable arrow type per extra column (null if every value is None)."""
    keys, types = list(episodes[0].columns), {}
    kinds = ((bool, pa.bool_()), (int, pa.int64()), (float, pa.float64()), (str, pa.string()))
    for key in keys:
        if not isinstance(key, str) or _own_column(key):
            raise LeRobotFormatError(f"column name {key!r} is one of lerobot's own")
    for i, ep in enumerate(episodes):
        if set(ep.columns) != set(keys):
            raise LeRobotFormatError(
                f"episode {i} has columns {sorted(ep.columns)}, episode 0 has {sorted(keys)}"
            )
        for key, value in ep.columns.items():
            t = next((t for py, t in kinds if isinstance(value, py)), None)
            if t is None and value is not None:
                raise LeRobotFormatError(
                    f"episode {i} column {key!r}: unsupported type {type(value).__name__}"
                )
            if t is not None and types.setdefault(key, t) != t:
                raise LeRobotFormatError(
                    f"episode {i} column {key!r} is {t}, an earlier episode's is {types[key]}"
                )
    return {key: types.get(key, pa.null()) for key in keys}


def _stats(batch: np.ndarray, count: int | None = None) -> dict[str, np.ndarray]:
    """Per-column stats of ``batch`` (m, c) as lerobot's get_feature_stats computes them for one
    batch: min, max, mean, std, count, and q01..q99 from a 5000-bin histogram."""
    calc = batch.astype(np.float64) if batch.dtype.kind in "bu" else batch
    lo, hi, mean = batch.min(axis=0), batch.max(axis=0), calc.mean(axis=0)
    out = {"min": lo, "max": hi, "mean": mean}
    if len(batch) < 2:  # lerobot's basic stats: numpy std, quantiles = mean
        out |= {"std": calc.std(axis=0), "count": np.array([count or len(batch)])}
        return out | {k: mean.copy() for k in QUANTILE_KEYS}
    out["std"] = np.sqrt(np.maximum(0, (calc**2).mean(axis=0) - mean**2))
    out["count"] = np.array([count or len(batch)])
    targets = np.array(QUANTILES) * len(batch)
    qs = np.empty((len(QUANTILES), batch.shape[1]))
    for c in range(batch.shape[1]):
        edges = np.linspace(lo[c] - 1e-10, hi[c] + 1e-10, _BINS + 1)
        cum = np.cumsum(np.histogram(calc[:, c], bins=edges)[0])
        for j, target in enumerate(targets):
            k = int(np.searchsorted(cum, target))
            if k == 0 or k >= len(cum):
                qs[j, c] = edges[0] if k == 0 else edges[-1]
                continue
            before, inside = cum[k - 1], cum[k] - cum[k - 1]
            frac = 0.0 if inside == 0 else (target - before) / inside
            qs[j, c] = edges[k] + frac * (edges[k + 1] - edges[k])
    return out | dict(zip(QUANTILE_KEYS, qs))


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's video stats: sampled frames, per channel, scaled to [0, 1], shape (3, 1, 1)."""
    n = len(frames)
    k = max(min(n, 100), min(int(n**0.75), 10_000))
    imgs = frames[np.round(np.linspace(0, n - 1, k)).astype(int)]
    h, w = imgs.shape[1:3]
    if max(h, w) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        imgs = imgs[:, ::step, ::step]
    stats = _stats(imgs.reshape(-1, 3), count=k)
    return {s: v if s == "count" else (v / 255.0).reshape(3, 1, 1) for s, v in stats.items()}


def _aggregate(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict]:
    """lerobot's aggregate_stats: count-weighted means/quantiles, pooled variance."""
    out = {}
    for key in per_episode[0]:
        s = [ep[key] for ep in per_episode]
        means, counts = np.stack([x["mean"] for x in s]), np.stack([x["count"] for x in s])
        total = counts.sum(axis=0)
        w = counts.reshape(counts.shape + (1,) * (means.ndim - counts.ndim))
        mean = (means * w).sum(axis=0) / total
        var = ((np.stack([x["std"] ** 2 for x in s]) + (means - mean) ** 2) * w).sum(axis=0)
        agg = {
            "min": np.stack([x["min"] for x in s]).min(axis=0),
            "max": np.stack([x["max"] for x in s]).max(axis=0),
            "mean": mean,
            "std": np.sqrt(var / total),
            "count": total,
        }
        for q in QUANTILE_KEYS:
            agg[q] = (np.stack([x[q] for x in s]) * w).sum(axis=0) / total
        out[key] = agg
    return out


def _encode_video(
    path: Path, clips: list[np.ndarray], fps: int, vcodec: str, crf: int, gop: int
) -> None:
    """Encode ``clips`` back to back into one mp4 stream, frame j of the file at pts j/fps."""
    options = {"g": str(gop), "crf": str(crf)}
    if vcodec == "libsvtav1":
        options["preset"] = "12"  # lerobot's default preset for libsvtav1
    path.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only (else ~40 lines per video)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(vcodec, rate=fps, options=options)
        stream.pix_fmt, stream.height, stream.width = "yuv420p", *clips[0].shape[1:3]
        pts = 0
        for clip in clips:
            for img in clip:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
                frame.pts, pts = pts, pts + 1
                out.mux(stream.encode(frame))
        out.mux(stream.encode())


def _video_info(path: Path) -> dict[str, Any]:
    """The "info" dict lerobot's get_video_info stores in a video feature."""
    with av.open(str(path)) as c:
        vs = c.streams.video[0]
        return {
            "video.height": vs.height,
            "video.width": vs.width,
            "video.codec": vs.codec.canonical_name,
            "video.pix_fmt": vs.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(vs.base_rate),
            "video.channels": 3,
            "has_audio": len(c.streams.audio) > 0,
        }


def _tasks_table(tasks: list[str]) -> pa.Table:
    """tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    idx, uni = "__index_level_0__", {"pandas_type": "unicode", "numpy_type": "object"}
    meta = {
        "index_columns": [idx],
        "column_indexes": [
            {"name": None, "field_name": None, **uni, "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": None, "field_name": idx, **uni, "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), idx: pa.array(tasks, pa.string())}
    )
    return table.replace_schema_metadata({"pandas": json.dumps(meta)})


def _write_json(data: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False))


def _write_parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _write_all(
    root: Path,
    episodes: Sequence[LeEpisode],
    lengths: list[int],
    features: dict,
    column_types: dict[str, pa.DataType],
    fps: int,
    robot_type: str | None,
    video: tuple[str, int, int],
) -> dict:
    """Write every file of the dataset under ``root``; return info.json's dict."""
    n_eps, starts = len(episodes), np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    tasks = list(dict.fromkeys(ep.task for ep in episodes))
    task_of = [tasks.index(ep.task) for ep in episodes]
    zeros = [0] * n_eps
    meta: dict[str, Any] = {
        "episode_index": list(range(n_eps)),
        "tasks": [[ep.task] for ep in episodes],
        "length": lengths,
        "data/chunk_index": zeros,
        "data/file_index": zeros,
        "dataset_from_index": starts[:-1],
        "dataset_to_index": starts[1:],
    }
    data: dict[str, pa.Array] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            path = root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            _encode_video(path, [ep.videos[key] for ep in episodes], fps, *video)
            ft["info"] = _video_info(path)
            meta |= {
                f"videos/{key}/chunk_index": zeros,
                f"videos/{key}/file_index": zeros,
                f"videos/{key}/from_timestamp": (starts[:-1] / fps).tolist(),
                f"videos/{key}/to_timestamp": (starts[1:] / fps).tolist(),
            }
        else:
            x = np.concatenate([ep.arrays[key] for ep in episodes])
            flat = pa.array(x.reshape(-1))
            data[key] = (
                flat if x.shape[1] == 1 else pa.FixedSizeListArray.from_arrays(flat, x.shape[1])
            )
    frame_index = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    defaults = {
        "timestamp": frame_index / fps,
        "frame_index": frame_index,
        "episode_index": np.repeat(np.arange(n_eps, dtype=np.int64), lengths),
        "index": np.arange(starts[-1], dtype=np.int64),
        "task_index": np.repeat(np.array(task_of, dtype=np.int64), lengths),
    }
    data |= {k: pa.array(v.astype(DEFAULT_FEATURES[k]["dtype"])) for k, v in defaults.items()}
    _write_parquet(pa.table(data), root / DATA_PATH.format(chunk_index=0, file_index=0))

    ep_stats = []
    for i, ep in enumerate(episodes):
        lo, hi = starts[i], starts[i + 1]
        st = {
            key: _image_stats(ep.videos[key]) if ft["dtype"] == "video" else _stats(ep.arrays[key])
            for key, ft in features.items()
        }
        ep_stats.append(st | {k: _stats(v[lo:hi].reshape(-1, 1)) for k, v in defaults.items()})
    for key in ep_stats[0]:
        for stat in ep_stats[0][key]:
            meta[f"stats/{key}/{stat}"] = [s[key][stat].tolist() for s in ep_stats]
    meta |= {"meta/episodes/chunk_index": zeros, "meta/episodes/file_index": zeros}
    table = pa.table({k: pa.array(v) for k, v in meta.items()})
    for key, t in column_types.items():
        table = table.append_column(
            pa.field(key, t), pa.array([ep.columns[key] for ep in episodes], type=t)
        )
    _write_parquet(table, root / EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_parquet(_tasks_table(tasks), root / "meta/tasks.parquet")
    stats = {k: {s: v.tolist() for s, v in st.items()} for k, st in _aggregate(ep_stats).items()}
    _write_json(stats, root / "meta/stats.json")
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n_eps,
        "total_frames": int(starts[-1]),
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": f"0:{n_eps}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if has_video else None,
        "features": {**features, **DEFAULT_FEATURES},
    }
    _write_json(info, root / "meta/info.json")
    return json.loads(json.dumps(info))


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_dataset(
    out: Path,
    episodes: Sequence[LeEpisode],
    *,
    fps: int,
    robot_type: str | None = None,
    names: dict[str, list[str]] | None = None,
    vcodec: str = "libsvtav1",
    crf: int = 30,
    gop: int = 2,
) -> dict:
    """Write a v3.0 dataset to directory ``out`` (must not exist yet, else LeRobotFormatError).
    Written to ``out`` + ".partial" and renamed when complete. Returns the info.json dict.
    All episodes must have the same feature names, dtypes and per-step shapes (else a clear error
    naming the episode and feature). n may differ per episode; n == 0 is an error. ``names``: dim
    names of 1-D array features for info.json (default None, as lerobot's default features)."""
    out = Path(out)
    if out.exists():
        raise LeRobotFormatError(f"{out} already exists")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0:
        raise LeRobotFormatError(f"fps must be a positive int, got {fps!r}")
    lengths, features = _features(episodes, dict(names or {}))
    column_types = _column_types(episodes)
    if any(ft["dtype"] == "video" for ft in features.values()):
        try:
            av.codec.Codec(vcodec, "w")
        except (av.FFmpegError, ValueError) as exc:
            raise LeRobotFormatError(f"video codec {vcodec!r} is not available: {exc}") from exc
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # a crashed earlier write's leftovers
    try:
        info = _write_all(
            partial, episodes, lengths, features, column_types, fps, robot_type, (vcodec, crf, gop)
        )
        for path in sorted(p for p in partial.rglob("*") if p.is_file()):
            _fsync(path)
        if out.exists():
            raise LeRobotFormatError(f"{out} appeared while writing")
        os.rename(partial, out)
        _fsync(out.parent)
    except av.FFmpegError as exc:
        raise LeRobotFormatError(f"video encoding with {vcodec!r} failed: {exc}") from exc
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return info
