"""Detectors on real robosuite episodes and on hand-made frames; audits of env and pixel."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from autoil.core import SuccessDetector
from episodes.format import Episode, read_episode
from episodes.synthetic import synthetic_episode
from success.audit import audit
from success.audit import main as audit_main
from success.config import PixelRuleConfig, SuccessConfig
from success.detectors import DetectorError
from success.detectors.env import EnvDetector
from success.detectors.pixel import PixelRule, rgb_to_hsv
from success.store_root import StoreRoot
from tests.success.conftest import N_EPISODES


def framed(frame: np.ndarray, gripper: float, n: int = 8) -> Episode:
    """A synthetic episode whose camera shows ``frame`` and whose gripper command is constant."""
    ep = synthetic_episode("ep-px", n, images=("agentview_image",), image_hw=frame.shape[:2])
    actions = ep.steps.actions.copy()
    actions[:, -1] = gripper
    obs = dict(ep.steps.obs, agentview_image=np.repeat(frame[None], n, axis=0))
    return dataclasses.replace(ep, steps=dataclasses.replace(ep.steps, actions=actions, obs=obs))


def cube_frame(row: int) -> np.ndarray:
    img = np.full((64, 64, 3), 235, np.uint8)
    img[row : row + 4, 30:34] = (185, 62, 73)  # the Lift cube's colour in agentview
    return img


def test_detectors_implement_the_protocol() -> None:
    assert isinstance(EnvDetector(), SuccessDetector)
    assert isinstance(PixelRule(PixelRuleConfig()), SuccessDetector)


def test_hsv_of_known_colours() -> None:
    hsv = rgb_to_hsv(np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [185, 62, 73]], np.uint8))
    assert np.allclose(hsv[:3, 0], [0, 120, 240]) and 350 < hsv[3, 0] < 360


def test_pixel_rule_on_hand_made_frames() -> None:
    rule = PixelRule(PixelRuleConfig())
    assert rule.detect(framed(cube_frame(18), gripper=1.0))[0]  # lifted, held
    assert not rule.detect(framed(cube_frame(33), gripper=1.0))[0]  # on the table
    assert not rule.detect(framed(cube_frame(18), gripper=-1.0))[0]  # gripper open
    assert PixelRule(PixelRuleConfig(gripper="any")).detect(framed(cube_frame(18), -1.0))[0]
    with pytest.raises(DetectorError, match="no camera"):
        PixelRule(PixelRuleConfig(camera="wrist_image")).detect(framed(cube_frame(18), 1.0))


def test_env_detector_needs_ground_truth(lift_files: list[Path]) -> None:
    ep = read_episode(lift_files[0])
    assert EnvDetector().detect(ep)[0] == ep.meta.env_success
    unknown = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, env_success=None))
    with pytest.raises(DetectorError, match="ground truth"):
        EnvDetector().detect(unknown)


def test_env_and_pixel_audits_on_the_fleet(lift_root: Path, capsys) -> None:
    root = StoreRoot(lift_root)
    env = audit(root, "env", SuccessConfig(), truth="env")
    assert env["n"] == N_EPISODES and env["error"] == 0.0 and env["fp"] == env["fn"] == 0
    pixel = audit(root, "pixel", SuccessConfig(), truth="env")
    print(
        f"pixel on {pixel['n']} Lift episodes: FP {pixel['fp']}/{pixel['fp'] + pixel['tn']}, "
        f"FN {pixel['fn']}/{pixel['fn'] + pixel['tp']}"
    )
    assert pixel["n"] == N_EPISODES and pixel["errors"] == 0 and pixel["error"] <= 0.25
    assert audit_main(["--root", str(lift_root), "--detector", "pixel", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["source"] == "offline" and report["let_in_wrongly"] == pixel["fp"]


def test_audit_reads_tags_when_the_detector_has_some(lift_root: Path) -> None:
    from bus.messages import Tag

    root = StoreRoot(lift_root)
    refs = root.episodes()
    for ref in refs:  # a detector that says "success" to everything
        root.append_tag(
            Tag(
                episode_id=ref.episode_id,
                label="success",
                score=1.0,
                detector="pixel",
                cell=ref.cell,
            )
        )
    report = audit(root, "pixel", SuccessConfig(), truth="env")
    failures = sum(not r.env_success for r in refs)
    assert report["source"] == "tags" and report["fp"] == failures and report["fp_rate"] == 1.0
