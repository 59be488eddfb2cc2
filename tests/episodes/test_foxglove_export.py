"""``autoil episodes export --format foxglove``: files in Foxglove's schemas, checked as a viewer
reads them (the official mcap reader, JSON messages validated against their JSON Schemas)."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from autoil.commands.episodes_cmd import main as episodes_main
from autoil.formats.foxglove_export import SCHEMAS
from episodes.format import write_episode
from episodes.synthetic import synthetic_episode


def _valid(value, schema, where):
    """The subset of JSON Schema the Foxglove schemas use: types and nested properties."""
    kind = schema.get("type")
    checks = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float)}
    assert isinstance(value, checks[kind]) and not isinstance(value, bool), (where, value)
    if kind == "object":
        for key, sub in schema.get("properties", {}).items():
            assert key in value, f"{where}: no {key}"
            _valid(value[key], sub, f"{where}.{key}")
    if kind == "array":
        for i, item in enumerate(value):
            _valid(item, schema["items"], f"{where}[{i}]")
    if kind == "integer" and "minimum" in schema:
        assert value >= schema["minimum"]


def _smooth_images(n, hw=(48, 64)):
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]]
    return np.stack(
        [
            np.stack([(x * 4 + 3 * t) % 256, (y * 5) % 256, np.full_like(x, 128)], -1)
            for t in range(n)
        ]
    ).astype(np.uint8)


def test_viewer_file_has_images_poses_and_plots(tmp_path, capsys):
    ep = synthetic_episode("ep-view", 8, images=("agentview_image",), image_hw=(48, 64))
    frames = _smooth_images(8)
    obs = dict(ep.steps.obs, agentview_image=frames)
    quat = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (8, 1))
    obs["robot0_eef_quat"] = quat
    from dataclasses import replace

    ep = replace(ep, steps=replace(ep.steps, obs=obs))
    write_episode(tmp_path / "demos" / "a.mcap", ep)
    out = tmp_path / "view"
    rc = episodes_main(
        ["export", "--format", "foxglove", "--root", str(tmp_path / "demos"), "--out", str(out)]
    )
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["episodes"] == 1 and summary["view_bytes"] > 0
    with open(out / "ep-view.mcap", "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        topics = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        assert topics["/camera/agentview"] == "foxglove.CompressedImage"
        assert topics["/eef_pose"] == "foxglove.PoseInFrame"
        assert topics["/action"] == topics["/obs/robot0_eef_pos"] == "autoil.Vector"
        assert "/obs/agentview_image" not in topics
        for s in summ.schemas.values():
            assert s.encoding == "jsonschema" and json.loads(s.data) == SCHEMAS[s.name]
        msgs: dict[str, list] = {}
        times = []
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            body = json.loads(message.data)
            _valid(body, SCHEMAS[schema.name], channel.topic)
            msgs.setdefault(channel.topic, []).append(body)
            if channel.topic == "/action":
                times.append(message.log_time)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(msgs["/camera/agentview"]) == 8 and len(msgs["/action"]) == 8
    # wall-clock times: the start plus each step's offset (t_ns of the synthetic episode: 50 ms)
    assert times[0] == ep.meta.started_unix_ns and times[1] - times[0] == 50_000_000
    first = msgs["/camera/agentview"][3]
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(first["data"]))))
    assert first["format"] == "jpeg" and img.shape == (48, 64, 3)
    assert np.abs(img.astype(int) - frames[3].astype(int)).mean() < 6
    np.testing.assert_allclose(msgs["/action"][2]["values"], ep.steps.actions[2], rtol=1e-6)
    pose = msgs["/eef_pose"][0]["pose"]
    assert pose["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    assert meta["episode"]["episode_id"] == "ep-view"


def test_no_match_is_an_error(tmp_path, capsys):
    write_episode(tmp_path / "d" / "a.mcap", synthetic_episode("ep-a", 3))
    rc = episodes_main(
        [
            "export",
            "--format",
            "foxglove",
            "--root",
            str(tmp_path / "d"),
            "--out",
            str(tmp_path / "v"),
            "--task",
            "Stack",
        ]
    )
    assert rc == 2 and "matches" in capsys.readouterr().err
    assert not (tmp_path / "v").exists()


@pytest.mark.parametrize("quality", ["0", "96"])
def test_quality_is_checked(tmp_path, capsys, quality):
    rc = episodes_main(
        [
            "export",
            "--format",
            "foxglove",
            "--root",
            str(tmp_path),
            "--out",
            str(tmp_path / "v"),
            "--quality",
            quality,
        ]
    )
    assert rc == 2 and "--quality" in capsys.readouterr().err
