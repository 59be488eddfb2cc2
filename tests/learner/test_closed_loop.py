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
machine (loaded by other test runs), trials seeds 100000..100007, ``CONFIG`` as below unless
said otherwise:
  trained (demo seeds 0..9)                             6/8, successes at steps 41-47
  the same with demo seeds 100..109 / 200..209          6/8 / 5/8, successes at steps 37-45
  untrained ([train] steps = 5)                         0/8
  400 steps but 8 demos (seeds 0.. / 100.. / 200..)     3/8 / 6/8 / 1/8 (hence 10 demos)
  10 demos but 300 steps (seeds 0..)                    3/8 (hence 400 steps)
  the old settings (800 steps, DDPM-100, horizon 100)   6/8 with demo seeds 0..9; the same
    weights sampled with DDPM-20 / DDPM-10: 5/8 / 6/8, so 10 reverse steps (K = 100, every
    10th timestep) sample as well; DDIM-8 had scored 0/8 with them (a separate open finding)
Every success came by step 47, so a horizon of 60 leaves margin and cuts the failed trials short.
CPU: 76-82 s user+sys for this test in ``AUTOIL_TEST_CPU_LOG`` there (85 s for the whole ``pytest
tests/learner/test_closed_loop.py`` process, imports included; one torch thread: the test runs
beside another pytest worker on 2 cores), down from 154-173 s with 800 steps, DDPM-100, horizon
100 and two threads (one thread alone saved little). Most of what is left is simulator steps
(~47 ms each there): ~600 in the 10 demos and up to 480 in the evaluation; training costs ~70 ms
a step at batch 32 (~97 ms at 64: per-op overhead, so fewer steps, not smaller batches, pay).
"""

from __future__ import annotations

import json

import pytest

from actors import demo
from autoil import cli

N_DEMOS = 10
TRIALS = 8
HORIZON = 60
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
sampler = "ddpm"                 # DDIM-8: 0/8 with the old weights
num_inference_steps = 10         # of num_train_timesteps = 100: every 10th; DDPM-100 no better
[train]
steps = 400                      # 300: 3/8
batch_size = 32
lr = 3e-3
lr_warmup_steps = 20
log_every = 100
seed = 42
num_threads = 1                  # beside another pytest worker on 2 cores
[data]
mixture = "aggregate"
"""


def _last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_policy_from_scripted_demos_lifts_the_cube(tmp_path, capsys):
    demos = tmp_path / "demos"
    assert (
        demo.main(
            [
                "--env",
                "Lift",
                "--episodes",
                str(N_DEMOS),
                "--out",
                str(demos),
                "--seed",
                "0",
                "--quality",
                "1.0",
            ]
        )
        == 0
    )
    made = _last_json(capsys)
    assert made["successes"] == N_DEMOS  # the demonstrator is an expert on Lift

    config = tmp_path / "closed_loop.toml"
    config.write_text(CONFIG)
    assert (
        cli.main(
            [
                "train",
                "--root",
                str(demos),
                "--config",
                str(config),
                "--out",
                str(tmp_path / "run"),
                "--no-progress",
            ]
        )
        == 0
    )
    trained = _last_json(capsys)

    assert (
        cli.main(
            [
                "eval",
                "--checkpoint",
                trained["checkpoint"],
                "--env",
                "Lift",
                "--trials",
                str(TRIALS),
                "--max-steps",
                str(HORIZON),
                "--json",
            ]
        )
        == 0
    )
    result = _last_json(capsys)
    loss = trained["metrics"]["losses/train"]
    print(f"closed loop: {result['successes']}/{TRIALS} successes, final loss {loss:.3f}")
    assert result["success_rule"] == "any" and result["horizon"] == HORIZON
    assert result["successes"] >= MIN_SUCCESSES, result["per_trial"]
