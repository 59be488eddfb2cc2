"""Reading LeRobot v3.0 datasets (ours or lerobot's own): :func:`read_dataset`.

Reads several data / episodes-metadata / video files, and episodes encoded one by one and
concatenated (lerobot's recorder) as well as our back-to-back streams; frame i of an episode is
the video frame within TOLERANCE_S of ``from_timestamp + i/fps``. The layout and the episode type:
:mod:`autoil.formats.lerobot_format`.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from autoil.formats.lerobot_format import (
    CODEBASE_VERSION,
    DEFAULT_FEATURES,
    TOLERANCE_S,
    LeEpisode,
    LeRobotFormatError,
    _own_column,
)

_READ_DTYPES = {
    "bool",
    "float16",
    "float32",
    "float64",
    *(f"{u}int{b}" for u in ("", "u") for b in (8, 16, 32, 64)),
}


def _read_parquet(root: Path, rel: str) -> pa.Table:
    if not (root / rel).is_file():
        raise LeRobotFormatError(f"{root}: missing {rel}")
    try:
        return pq.read_table(root / rel)
    except (pa.ArrowException, OSError) as exc:
        raise LeRobotFormatError(f"{root}: unreadable {rel}: {exc}") from exc


def _read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task string; the strings are tasks.parquet's (pandas) index column."""
    table = _read_parquet(root, "meta/tasks.parquet")
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    names = [c for c in meta.get("index_columns", []) if isinstance(c, str)] + ["task"]
    col = next((c for c in names if c in table.column_names), None)
    if col is None or "task_index" not in table.column_names:
        raise LeRobotFormatError(f"{root}: meta/tasks.parquet has no task strings or task_index")
    return dict(zip(table["task_index"].to_pylist(), table[col].to_pylist()))


def _to_numpy(col: pa.ChunkedArray, ft: dict, n: int, where: str) -> np.ndarray:
    """A data column (scalar or list per row) as an (n, d) array of the declared dtype."""
    arr = col.combine_chunks()
    if arr.null_count:
        raise LeRobotFormatError(f"{where}: has nulls")
    if isinstance(arr, (pa.ListArray, pa.LargeListArray, pa.FixedSizeListArray)):
        arr = arr.flatten()
    x = arr.to_numpy(zero_copy_only=False)
    if x.size != n * ft["shape"][0]:
        raise LeRobotFormatError(f"{where}: {x.size} values for {n} steps of shape {ft['shape']}")
    return x.reshape(n, ft["shape"][0]).astype(ft["dtype"])


def _decode(path: Path, start: float, n: int, fps: int, where: str) -> np.ndarray:
    """Frames at ``start + i/fps`` (i < n) of the mp4 at ``path``, each within TOLERANCE_S."""
    frames: list[np.ndarray | None] = [None] * n
    try:
        with av.open(str(path)) as c:
            vs = c.streams.video[0]
            vs.thread_type = "AUTO"
            c.seek(int(start / vs.time_base), stream=vs, backward=True)
            for fr in c.decode(vs):
                t = float(fr.pts * vs.time_base)
                j = round((t - start) * fps)
                if j >= n:
                    break
                if j >= 0 and abs(t - (start + j / fps)) < TOLERANCE_S:
                    frames[j] = fr.to_ndarray(format="rgb24")
    except (av.FFmpegError, IndexError) as exc:
        raise LeRobotFormatError(f"{where}: cannot decode {path}: {exc}") from exc
    if missing := [i for i, f in enumerate(frames) if f is None]:
        raise LeRobotFormatError(
            f"{where}: {path} has no frame within {TOLERANCE_S} s of frame(s) {missing[:5]} of {n}"
        )
    return np.stack(frames)


def _read_episode(
    root: Path,
    info: dict,
    r: dict,
    tasks: dict[int, str],
    tables: dict[str, tuple[pa.Table, np.ndarray]],
    decode: bool,
) -> LeEpisode:
    """Episode row ``r`` of meta/episodes with its data rows (``tables``: cache by file)."""
    ep, n, lo, fps = r["episode_index"], r["length"], r["dataset_from_index"], info["fps"]
    where = f"{root} episode {ep}"
    rel = info["data_path"].format(
        chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
    )
    if rel not in tables:
        table = _read_parquet(root, rel)
        tables[rel] = (table, table["index"].to_numpy())
    table, index = tables[rel]
    off = int(lo - index[0]) if len(index) else -1
    rows = table.slice(max(off, 0), n)
    if (
        r["dataset_to_index"] - lo != n
        or off < 0
        or not np.array_equal(index[off : off + n], np.arange(lo, lo + n))
        or (rows["episode_index"].to_numpy() != ep).any()
    ):
        raise LeRobotFormatError(
            f"{where}: length {n}, but rows {lo}..{r['dataset_to_index']} "
            f"of {rel} are not that episode's"
        )
    task_ids = set(rows["task_index"].to_pylist())
    if len(task_ids) != 1 or not task_ids <= set(tasks):
        raise LeRobotFormatError(f"{where}: task_index {sorted(task_ids)} is not one known task")
    arrays, videos = {}, {}
    for key, ft in info["features"].items():
        if key in DEFAULT_FEATURES:
            continue
        if ft["dtype"] != "video":
            arrays[key] = _to_numpy(rows[key], ft, n, f"{where} {key!r}")
            continue
        start, end = r[f"videos/{key}/from_timestamp"], r[f"videos/{key}/to_timestamp"]
        if abs((end - start) * fps - n) > 0.5:
            raise LeRobotFormatError(
                f"{where} {key!r}: video span {start}..{end} s is not {n} frames at {fps} fps"
            )
        if decode:
            vrel = info["video_path"].format(
                video_key=key,
                chunk_index=r[f"videos/{key}/chunk_index"],
                file_index=r[f"videos/{key}/file_index"],
            )
            if not (root / vrel).is_file():
                raise LeRobotFormatError(f"{root}: missing {vrel}")
            videos[key] = _decode(root / vrel, start, n, fps, f"{where} {key!r}")
            if list(videos[key].shape[1:]) != list(ft["shape"]):
                raise LeRobotFormatError(
                    f"{where} {key!r}: frames {videos[key].shape[1:]}, info.json says {ft['shape']}"
                )
    columns = {k: v for k, v in r.items() if not _own_column(k)}
    return LeEpisode(tasks[task_ids.pop()], arrays, videos, columns)


def read_dataset(root: Path, *, decode_videos: bool = True) -> tuple[dict, list[LeEpisode]]:
    """Read a v3.0 dataset (ours or lerobot's): (info.json dict, episodes in episode_index order)
    with arrays per feature (dtype as declared in info.json, the default features not included),
    videos decoded to (n, H, W, 3) uint8 (``{}`` unless ``decode_videos``) from the episode's
    from/to timestamps, the task string from tasks.parquet, and every meta/episodes column that
    is not one of lerobot's own in ``columns``. Only 1-D numeric and video features, and one task
    per episode, are supported. An unknown codebase_version, missing files, or inconsistent
    lengths -> LeRobotFormatError."""
    root = Path(root)
    try:
        info = json.loads((root / "meta/info.json").read_text())
        version = info["codebase_version"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LeRobotFormatError(f"{root}: no readable meta/info.json ({exc!r})") from exc
    if version != CODEBASE_VERSION:
        raise LeRobotFormatError(
            f"{root}: codebase_version {version!r}, only {CODEBASE_VERSION!r} is supported"
        )
    try:
        for key, ft in info["features"].items():
            if ft["dtype"] != "video" and (
                ft["dtype"] not in _READ_DTYPES or len(ft["shape"]) != 1
            ):
                raise LeRobotFormatError(
                    f"{root}: feature {key!r} ({ft['dtype']} {ft['shape']})"
                    " is not supported (only 1-D numeric and video)"
                )
        tasks = _read_tasks(root)
        files = sorted((root / "meta/episodes").glob("*/*.parquet"))
        rows = []
        for path in files:
            t = _read_parquet(root, str(path.relative_to(root)))
            rows += t.select([c for c in t.column_names if not c.startswith("stats/")]).to_pylist()
        rows.sort(key=lambda r: r["episode_index"])
        if not files or [r["episode_index"] for r in rows] != list(range(info["total_episodes"])):
            raise LeRobotFormatError(
                f"{root}: meta/episodes/*/*.parquet rows are not episodes "
                f"0..{info['total_episodes']}-1"
            )
        if sum(r["length"] for r in rows) != info["total_frames"]:
            raise LeRobotFormatError(f"{root}: episode lengths do not add up to total_frames")
        tables: dict[str, tuple[pa.Table, np.ndarray]] = {}
        episodes = [_read_episode(root, info, r, tasks, tables, decode_videos) for r in rows]
    except (KeyError, TypeError) as exc:
        raise LeRobotFormatError(f"{root}: missing or malformed field/column {exc}") from exc
    return info, episodes
