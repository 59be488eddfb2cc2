"""Closed-loop learning: a small Diffusion Policy trained on a few scripted Lift demos lifts the
cube in simulation.

In one process and through the commands a user runs: ``autoil demo`` makes ``N_DEMOS`` scripted
low-dim Lift demonstrations (quality 1.0, seeds 0..), ``autoil train`` trains ``CONFIG`` on them
(a one-level U-Net, 64 channels, ~0.2M parameters), ``autoil eval`` rolls the checkpoint out on
``TRIALS`` seeded trials (seeds 100000.., any-step success rule, horizon ``HORIZON``) and the test
asserts at least ``MIN_SUCCESSES`` successes. The whole chain is seeded (demo starts and styles,
weights, sampler, evaluation starts and sampling noise), so the result is a function of the code.

Why the bound is real: lifting the cube needs reaching it, closing the gripper on it and rising,
which no policy does by chance within the horizon. Measured 2026-12-16 on this project's 2-core
machine (loaded by other test runs), trials seeds 100000..100007:
  trained (demo seeds 0..9)                             6/8 in 3 runs (2 compared: same weights)
  the same with demo seeds 100..109 / 200..209          5/8 / 7/8
  untrained ([train] steps = 5, loss 1.08)              0/8
  observation keys concatenated in reverse at eval      0/8
  the same weights sampled with DDIM-8 instead          0/8 (hence DDPM-100, the paper's sampler)
CPU: 154-173 s user+sys for ``pytest tests/learner/test_closed_loop.py`` there (imports
included; ~40 ms per simulator step then, STACK.md measured ~5 ms): 10 demos, 800 steps at batch
32 and 8 trials of up to 100 steps are what it takes to pass with margin at this size.
"""

from __future__ import annotations

import json

import pytest

from actors import demo
from autoil import cli

N_DEMOS = 10
TRIALS = 8
HORIZON = 100
MIN_SUCCESSES = 3

CONFIG = """
[policy]
name = "closed-loop-lift"
obs_keys = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
n_obs_steps = 2
horizon = 16
n_action_steps = 8
down_dims = [64]                 # one level: loss 0.10 after 200 steps; [32, 64]: 0.43
diffusion_step_embed_dim = 32
sampler = "ddpm"                 # DDIM-8: 0/8 with the same weights
num_inference_steps = 100
[train]
steps = 800
batch_size = 32
lr = 3e-3
lr_warmup_steps = 20
log_every = 200
seed = 42
num_threads = 2
[data]
mixture = "aggregate"
"""


def _last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_policy_from_scripted_demos_lifts_the_cube(tmp_path, capsys):
    demos = tmp_path / "demos"
    assert demo.main(["--env", "Lift", "--episodes", str(N_DEMOS), "--out", str(demos),
                      "--seed", "0", "--quality", "1.0"]) == 0  # fmt: skip
    made = _last_json(capsys)
    assert made["successes"] == N_DEMOS  # the demonstrator is an expert on Lift

    config = tmp_path / "closed_loop.toml"
    config.write_text(CONFIG)
    assert cli.main(["train", "--root", str(demos), "--config", str(config),
                     "--out", str(tmp_path / "run"), "--no-progress"]) == 0  # fmt: skip
    trained = _last_json(capsys)

    assert cli.main(["eval", "--checkpoint", trained["checkpoint"], "--env", "Lift", "--trials",
                     str(TRIALS), "--max-steps", str(HORIZON), "--json"]) == 0  # fmt: skip
    result = _last_json(capsys)
    loss = trained["metrics"]["losses/train"]
    print(f"closed loop: {result['successes']}/{TRIALS} successes, final loss {loss:.3f}")
    assert result["success_rule"] == "any" and result["horizon"] == HORIZON
    assert result["successes"] >= MIN_SUCCESSES, result["per_trial"]
