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
