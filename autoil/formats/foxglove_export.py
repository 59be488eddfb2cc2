"""``autoil episodes export --format foxglove``: episodes -> MCAP files that Foxglove displays.

    autoil episodes export --format foxglove --root DIR --out VIEWDIR \\
        [--task Lift] [--source autonomous] [--label success] [--round 1] [--run RUN] [--quality 90]

autoil's own episode files keep every step's array as msgpack (``docs/episode-format.md``): exact
and fast to read, but Foxglove knows no schema for them, so it lists the channels and shows no
image or plot. This command writes, per episode, a second MCAP file ``VIEWDIR/<episode_id>.mcap``
with channels in Foxglove's well-known schemas, JSON-encoded with JSON Schemas (no extra library):

- ``/camera/<name>``: ``foxglove.CompressedImage`` (JPEG, ``--quality``) of ``obs/<name>_image``;
- ``/eef_pose``: ``foxglove.PoseInFrame`` (frame ``world``) of ``robot0_eef_pos`` and
  ``robot0_eef_quat`` (x, y, z, w), when the episode has both;
- ``/action``, ``/obs/<key>`` (every observation with 1-D steps), ``/reward``: ``autoil.Vector``,
  ``{timestamp, values: [...]}``.

In Foxglove: an Image panel on ``/camera/agentview``, a Plot panel on ``/action.values[0]`` or
``/obs/robot0_eef_pos.values[2]``, a 3D panel on ``/eef_pose``. Times are wall-clock: the episode's
``started_unix_ns`` plus each step's offset from the first (its ``t_ns`` when the start is unknown).
The episode's metadata record ``episode`` and its tags (record ``tags``) are copied, so the file
says what it shows. The store's files are not touched: the viewer files are derived copies (size:
see ``bench/RESULTS.md``). Each file is written atomically (``.partial`` then rename).
Exit status: 0 written, 2 nothing written (bad arguments, no match).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from PIL import Image

from bus.messages import SOURCES, EpisodeQuery
from episodes.format import Episode, read_episode
from episodes.meta_record import meta_to_record
from replay_store.offline import (
    Unreadable,
    add_skip_flag,
    open_index,
    query_all,
    unreadable_mode,
)

_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0},
    },
}
_XYZ = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_XYZW = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": _XYZ, "orientation": _XYZW}},
        },
    },
    "autoil.Vector": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "values": {"type": "array", "items": {"type": "number"}},
        },
    },
}
IMAGE_SUFFIX = "_image"
POSE_KEYS = ("robot0_eef_pos", "robot0_eef_quat")


def wall_times(ep: Episode) -> np.ndarray:
    """Per-step wall-clock ns (see the module doc)."""
    t = np.asarray(ep.steps.t_ns, dtype=np.int64)
    if ep.meta.started_unix_ns > 0 and len(t):
        return ep.meta.started_unix_ns + (t - t[0])
    return t


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns) // 1_000_000_000, "nsec": int(ns) % 1_000_000_000}


def jpeg(frame: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def view_channels(ep: Episode, quality: int) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """``(topic, schema name, one JSON message per step)`` for every channel of the view."""
    obs, times = ep.steps.obs, wall_times(ep)
    stamps = [_stamp(t) for t in times]
    out: list[tuple[str, str, list[dict[str, Any]]]] = []
    for key in sorted(k for k in obs if k.endswith(IMAGE_SUFFIX)):
        arr = obs[key]
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            continue  # not an RGB camera stream: shown nowhere rather than mis-shown
        cam = key[: -len(IMAGE_SUFFIX)]
        out.append(
            (
                f"/camera/{cam}",
                "foxglove.CompressedImage",
                [
                    {
                        "timestamp": s,
                        "frame_id": cam,
                        "format": "jpeg",
                        "data": base64.b64encode(jpeg(f, quality)).decode("ascii"),
                    }
                    for s, f in zip(stamps, arr)
                ],
            )
        )
    if all(k in obs for k in POSE_KEYS):
        pos, quat = (np.asarray(obs[k], dtype=np.float64) for k in POSE_KEYS)
        out.append(
            (
                "/eef_pose",
                "foxglove.PoseInFrame",
                [
                    {
                        "timestamp": s,
                        "frame_id": "world",
                        "pose": {
                            "position": dict(zip("xyz", map(float, p))),
                            "orientation": dict(zip("xyzw", map(float, q))),
                        },
                    }
                    for s, p, q in zip(stamps, pos, quat)
                ],
            )
        )
    vectors = [("/action", ep.steps.actions)]
    vectors += [
        (f"/obs/{k}", v)
        for k, v in sorted(obs.items())
        if not k.endswith(IMAGE_SUFFIX) and v.ndim == 2
    ]
    if ep.steps.rewards is not None:
        vectors.append(("/reward", np.asarray(ep.steps.rewards).reshape(len(times), -1)))
    for topic, arr in vectors:
        rows = np.asarray(arr, dtype=np.float64).tolist()
        out.append(
            (topic, "autoil.Vector", [{"timestamp": s, "values": r} for s, r in zip(stamps, rows)])
        )
    return out


def write_view(path: Path, ep: Episode, tags: list[dict[str, Any]], quality: int = 90) -> int:
    """Write the viewer file of ``ep`` to ``path`` atomically; returns its size in bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    times = wall_times(ep)
    try:
        with open(partial, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="autoil-foxglove/1")
            schema_ids = {
                name: w.register_schema(name, "jsonschema", json.dumps(s).encode())
                for name, s in SCHEMAS.items()
            }
            for topic, schema, msgs in view_channels(ep, quality):
                cid = w.register_channel(topic, "json", schema_ids[schema])
                for i, (t, m) in enumerate(zip(times, msgs)):
                    w.add_message(
                        cid,
                        log_time=int(t),
                        publish_time=int(t),
                        sequence=i,
                        data=json.dumps(m, separators=(",", ":")).encode(),
                    )
            w.add_metadata("episode", meta_to_record(ep.meta))
            w.add_metadata("tags", {"json": json.dumps(tags, sort_keys=True)})
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path.stat().st_size


def export_foxglove(
    root: Path,
    out: Path,
    query: EpisodeQuery,
    quality: int = 90,
    unreadable: Unreadable = "error",
) -> dict:
    """One viewer file per matching episode of ``root`` (store root or folder) into ``out`` (a
    folder's unreadable files: an error, or with ``unreadable="skip"`` left out and listed)."""
    root, out = Path(root), Path(out)
    written, skipped, sizes = [], [], {"data_bytes": 0, "view_bytes": 0}
    with open_index(root, unreadable) as off:
        rows = query_all(off.index, query)
        if not rows:
            raise FileNotFoundError(f"no episode in {root} matches the filters")
        for row in rows:
            if row["n_steps"] == 0:
                skipped.append(row["episode_id"])
                continue
            ep = read_episode(root / row["path"])
            tags = off.index.tags(row["episode_id"])
            size = write_view(out / f"{row['episode_id']}.mcap", ep, tags, quality)
            sizes["data_bytes"] += row["size_bytes"]
            sizes["view_bytes"] += size
            written.append(row["episode_id"])
            print(
                f"{row['episode_id']}: {ep.meta.n_steps} steps, {size / 1e6:.2f} MB",
                file=sys.stderr,
                flush=True,
            )
    return {
        "out": str(out),
        "format": "foxglove",
        "episodes": len(written),
        "skipped_empty": skipped,
        **sizes,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="autoil episodes export --format foxglove", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--root", required=True, type=Path, help="store root, or any folder of episode files"
    )
    p.add_argument("--format", required=True, choices=("foxglove",))
    p.add_argument("--out", required=True, type=Path, metavar="VIEWDIR")
    p.add_argument("--task")
    p.add_argument("--source", choices=SOURCES)
    p.add_argument("--label", choices=("success", "failure", "error", "untagged"))
    p.add_argument("--round", type=int)
    p.add_argument("--run", dest="run_id", help="run id (autoil run's)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality 1-95 (default 90)")
    add_skip_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 1 <= args.quality <= 95:
        print("autoil episodes export: --quality must be in 1..95", file=sys.stderr)
        return 2
    try:
        query = EpisodeQuery(
            task=args.task,
            source=args.source,
            label=args.label,
            round=args.round,
            run_id=args.run_id,
        )
        mode = unreadable_mode(args)
        summary = export_foxglove(args.root, args.out, query, args.quality, mode)
    except (OSError, ValueError) as exc:
        print(f"autoil episodes export: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0
