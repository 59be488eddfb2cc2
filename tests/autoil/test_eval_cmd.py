"""``autoil eval`` answers a wrong file in words: the learner's training state (an easy file to
pick by mistake) is named as such, with the run's checkpoint to pass instead (issue 17)."""

from __future__ import annotations

import numpy as np
from safetensors.numpy import save as np_save

from autoil import cli
from tests.policies.conftest import one_torch_thread  # noqa: F401 - the same autouse fixture
from tests.policies.tiny import tiny_run


def test_eval_of_the_training_state_names_it_and_the_checkpoint(tmp_path, capsys) -> None:
    checkpoint = tiny_run(tmp_path / "run")
    state = tmp_path / "run" / "state" / "last.safetensors"
    rc = cli.main(["eval", "--checkpoint", str(state), "--env", "Lift", "--trials", "1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "resumable training state" in err and "not a policy checkpoint" in err
    assert str(checkpoint) in err and "'sha256'" not in err


def test_eval_of_a_foreign_safetensors_file_says_so(tmp_path, capsys) -> None:
    other = tmp_path / "weights.safetensors"
    other.write_bytes(np_save({"w": np.zeros(2, np.float32)}))
    rc = cli.main(["eval", "--checkpoint", str(other), "--env", "Lift", "--trials", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "without autoil's policy metadata" in err and "<version>.safetensors" in err


def test_object_xy_scale_starts_trials_out_of_distribution(tmp_path, capsys) -> None:
    """--object-xy-scale S: each trial's cube starts in the ring between rho_0's placement box
    and that box x S, along the ray of the seed's own draw (none inside rho_0's box: before
    issue 40 the offset was only scaled, and ~1/S^2 of the starts stayed in rho_0); a scale that
    is not out of distribution is refused."""
    from actors.sim import reset_skills as skills
    from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
    from autoil.commands.eval_cmd import trial_reset

    cell = RobosuiteCell(SimCellConfig(task="Lift"))
    try:
        centre = skills.sampler_reference(cell.env)["cube"][:2]
        box = skills.placement_bounds(cell.env)["cube"]
        wide = skills.placement_bounds(cell.env, 3.0)["cube"]
        for seed in range(100_000, 100_006):
            trial_reset(cell, seed)
            near = cell.privileged()["cube_pos"][:2] - centre
            trial_reset(cell, seed, 3.0)
            far = cell.privileged()["cube_pos"][:2]
            assert not box.contains(np.array([*far, box.z]), 0.0), (seed, far)  # never rho_0
            assert wide.contains(np.array([*far, wide.z]), 2e-3), (seed, far)
            cos = np.dot(far - centre, near) / (np.linalg.norm(far - centre) * np.linalg.norm(near))
            assert cos > 0.99, (seed, cos)  # the seed's own direction
    finally:
        cell.close()
    checkpoint = tiny_run(tmp_path / "run")
    rc = cli.main(
        [
            "eval",
            "--checkpoint",
            str(checkpoint),
            "--env",
            "Lift",
            "--trials",
            "1",
            "--object-xy-scale",
            "0",
        ]
    )
    assert (
        rc == 2 and "--object-xy-scale must be 1 (rho_0) or a number > 1" in capsys.readouterr().err
    )
