"""One stored episode -> Rerun: camera images, end-effector trajectory, actions, tag, metadata.

Entities under ``/episodes/{episode_id}``: ``camera/<cam>`` (Image per step), ``eef`` (the pose
per step), ``eef_path`` (the whole path, static), ``action`` (one series per action dimension),
``obs/<key>`` (other low-dim observations), ``tag`` (text), ``meta`` (a text document, static).
Timelines: ``step`` (sequence) and ``episode_time`` (seconds since the first step). Whole
columns go out with ``send_columns``; images one row per step.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from episodes.format import Episode

EEF_POS, EEF_QUAT = "robot0_eef_pos", "robot0_eef_quat"


def episode_blueprint(episode_id: str, cameras: Sequence[str]) -> rrb.Blueprint:
    root = f"/episodes/{episode_id}"
    cams = [rrb.Spatial2DView(origin=f"{root}/camera/{c}", name=c) for c in cameras]
    top = rrb.Horizontal(
        *cams,
        rrb.Spatial3DView(
            origin=root, name="end effector", contents=[f"+ {root}/eef/**", f"+ {root}/eef_path"]
        ),
    )
    plots = rrb.Horizontal(
        rrb.TimeSeriesView(origin=f"{root}/action", name="actions"),
        rrb.TextDocumentView(origin=f"{root}/meta", name="episode"),
        rrb.TextLogView(origin=f"{root}/tag", name="tag"),
    )
    return rrb.Blueprint(rrb.Vertical(top, plots, row_shares=[3, 2]))


def log_episode(rec: rr.RecordingStream, ep: Episode, tags: Sequence[dict] = ()) -> None:
    """Log ``ep`` into ``rec``; ``tags``: the store's tag rows of it (label, detector, score)."""
    meta, steps = ep.meta, ep.steps
    root = f"episodes/{meta.episode_id}"
    n = int(steps.actions.shape[0])
    t_s = (steps.t_ns - steps.t_ns[0]).astype(np.float64) / 1e9 if n else np.zeros(0)
    index = [
        rr.TimeColumn("step", sequence=np.arange(n)),
        rr.TimeColumn("episode_time", duration=t_s),
    ]
    cameras = sorted(k[: -len("_image")] for k in steps.obs if k.endswith("_image"))
    rec.send_blueprint(episode_blueprint(meta.episode_id, cameras))
    rec.log(
        f"{root}/meta",
        rr.TextDocument(
            json.dumps(asdict(meta), indent=1, default=str), media_type="text/markdown"
        ),
        static=True,
    )
    if n:
        rec.send_columns(
            f"{root}/action",
            indexes=index,
            columns=rr.Scalars.columns(scalars=steps.actions.astype(np.float64)),
        )
    for key, arr in sorted(steps.obs.items()):
        if key.endswith("_image") or arr.ndim != 2 or key in (EEF_POS, EEF_QUAT) or not n:
            continue
        rec.send_columns(
            f"{root}/obs/{key}",
            indexes=index,
            columns=rr.Scalars.columns(scalars=arr.astype(np.float64)),
        )
    pos = steps.obs.get(EEF_POS)
    if pos is not None and n:
        rec.log(
            f"{root}/eef_path", rr.LineStrips3D([pos.astype(np.float32)], radii=0.003), static=True
        )
        rec.send_columns(
            f"{root}/eef",
            indexes=index,
            columns=rr.Points3D.columns(positions=pos.astype(np.float32)),
        )
    for i in range(n):
        rec.set_time("step", sequence=i)
        rec.set_time("episode_time", duration=float(t_s[i]))
        for cam in cameras:
            rec.log(f"{root}/camera/{cam}", rr.Image(steps.obs[f"{cam}_image"][i]))
    rec.set_time("step", sequence=max(n - 1, 0))
    for text in tag_lines(ep, tags):
        rec.log(f"{root}/tag", rr.TextLog(text))


def tag_lines(ep: Episode, tags: Sequence[dict]) -> list[str]:
    """Human-readable outcome lines: every tag, and the simulator's ground truth."""
    lines = [f"{t['label']} by {t['detector']} (score {float(t['score']):.2f})" for t in tags]
    if ep.meta.env_success is not None:
        lines.append(f"simulator ground truth: {'success' if ep.meta.env_success else 'failure'}")
    return lines or ["untagged"]
