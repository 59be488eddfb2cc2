"""The success classifier: trained by the CLI on a tiny labelled store, saved, loaded, audited."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from episodes.format import read_episode
from success.audit import main as audit_main
from success.detectors.classifier import ClassifierDetector
from success.train import main as train_main
from tests.success.conftest import N_EPISODES


def test_train_save_load_detect(
    lift_root: Path,
    lift_files: list[Path],
    capsys,
) -> None:
    out = lift_root / "clf" / "lift"
    rc = train_main(
        [
            "--root",
            str(lift_root),
            "--out",
            str(out),
            "--camera",
            "agentview",
            "--image-size",
            "32",
            "32",
            "--epochs",
            "3",
            "--val-fraction",
            "0.5",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["n"] == N_EPISODES and summary["n_val"] >= 2
    assert 0.0 <= summary["val_error_at_0.5"] <= 1.0 and 0.0 <= summary["threshold"] <= 1.0
    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar["image_hw"] == [32, 32]
    assert len(sidecar["train"]["val_ids"]) == summary["n_val"]
    det = ClassifierDetector(out.with_suffix(".safetensors"))
    label, score = det.detect(read_episode(lift_files[0]))
    assert isinstance(label, bool) and 0.0 <= score <= 1.0 and det.version == summary["version"]
    assert (
        audit_main(
            [
                "--root",
                str(lift_root),
                "--detector",
                "classifier",
                "--task",
                "Lift",
                "--checkpoint",
                str(out.with_suffix(".safetensors")),
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out.strip())["n"] == N_EPISODES


def test_tampered_checkpoint_is_refused(lift_root: Path) -> None:
    out = lift_root / "clf" / "x"
    assert (
        train_main(
            [
                "--root",
                str(lift_root),
                "--out",
                str(out),
                "--image-size",
                "16",
                "16",
                "--epochs",
                "1",
            ]
        )
        == 0
    )
    weights = out.with_suffix(".safetensors")
    weights.write_bytes(weights.read_bytes()[:-4] + b"\x00\x00\x00\x00")
    with pytest.raises(ValueError, match="does not match"):
        ClassifierDetector(weights)


def test_train_without_labels_is_a_clear_error(tmp_path: Path, capsys) -> None:
    (tmp_path / "episodes").mkdir()
    assert train_main(["--root", str(tmp_path)]) == 2
    assert "no labelled Lift episodes" in capsys.readouterr().err
