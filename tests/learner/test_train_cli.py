"""``autoil train`` on two real scripted Lift demos, then ``autoil eval`` on its checkpoint."""

import json

import pytest

from actors import demo
from autoil import cli
from policies.checkpoint import load_checkpoint

TINY = """
[policy]
name = "tiny-lift"
down_dims = [16, 32]
diffusion_step_embed_dim = 16
sampler = "ddim"
num_inference_steps = 2
[train]
steps = 3
batch_size = 16
lr_warmup_steps = 2
log_every = 2
num_threads = 1
[data]
mixture = "aggregate"
"""


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    assert demo.main(["--env", "Lift", "--episodes", "2", "--out", str(out), "--seed", "0"]) == 0
    return out


def test_train_then_resume_then_eval(demos, tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "run"
    args = [
        "train",
        "--root",
        str(demos),
        "--config",
        str(config),
        "--out",
        str(out),
        "--no-progress",
    ]
    assert cli.main([*args, "--steps", "5"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["step"] == 5 and first["episodes"] == 2
    policy, meta = load_checkpoint(out / "checkpoints" / f"{first['version']}.safetensors")
    assert meta.version == first["version"] and meta.spec.obs["object"].shape == (10,)
    assert set(first["metrics"]) >= {"losses/train", "charts/lr", "timing/samples_per_s"}

    assert cli.main([*args, "--steps", "7"]) == 0  # resumes from step 5
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["step"] == 7
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["charts/step"] for x in lines] == [2, 4, 5, 6, 7]

    assert (
        cli.main(
            [
                "eval",
                "--checkpoint",
                first["checkpoint"],
                "--env",
                "Lift",
                "--trials",
                "2",
                "--max-steps",
                "16",
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["trials"] == 2 and 0 <= result["successes"] <= 2
    assert result["success_rule"] == "any" and result["horizon"] == 16  # recorded protocol
    assert [t["seed"] for t in result["per_trial"]] == [100_000, 100_001]
    lo, hi = result["ci95"]
    assert 0 <= lo <= result["success_rate"] <= hi <= 1


def test_unknown_config_key_is_an_error(demos, tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(TINY.replace("steps = 3", "stepz = 3"))
    rc = cli.main(
        ["train", "--root", str(demos), "--config", str(config), "--out", str(tmp_path / "o")]
    )
    assert rc == 2 and "stepz" in capsys.readouterr().err


def test_wilson_interval():
    from autoil.results.stats import wilson_interval

    lo, hi = wilson_interval(25, 50)
    assert lo == pytest.approx(0.3664, abs=1e-3) and hi == pytest.approx(0.6336, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_shipped_configs_load():
    from pathlib import Path

    from bus.config import read_toml
    from learner.train import load_experiment

    root = Path(__file__).resolve().parents[2] / "configs"
    smoke = load_experiment(read_toml(root / "lift_smoke.toml"))
    lift = load_experiment(read_toml(root / "lift.toml"))
    square = load_experiment(read_toml(root / "square_image.toml"))
    assert lift.policy.down_dims == (256, 512, 1024) and lift.policy.diffusion_step_embed_dim == 256
    assert square.policy.image_keys == ("agentview_image", "robot0_eye_in_hand_image")
    assert square.policy.down_dims == (512, 1024, 2048) and square.train.batch_size == 64
    assert smoke.train.device == "cpu"
