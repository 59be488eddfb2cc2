"""The normaliser's modes: limits per dimension, max_abs with one shared scale, identity."""

import numpy as np
import pytest
import torch

from policies.diffusion import DiffusionConfig
from policies.diffusion.normalizer import LinearNormalizer


def test_modes_fit_what_they_say():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-3, 5, (100, 3))
    grip = rng.uniform(0, 0.04, (100, 2))
    quat = rng.uniform(-1, 1, (100, 4))
    n = LinearNormalizer()
    n.fit(
        {"pos": pos, "grip": grip, "quat": quat, "other": pos},
        {"pos": "max_abs", "grip": "max_abs", "quat": "identity"},
    )
    peak = max(np.abs(pos).max(), np.abs(grip).max())  # one scale over both max_abs keys
    for key, x in (("pos", pos), ("grip", grip)):
        y = n.normalize(key, torch.tensor(x, dtype=torch.float32))
        assert torch.allclose(y, torch.tensor(x / peak, dtype=torch.float32), atol=1e-6)
    assert torch.equal(
        n.normalize("quat", torch.tensor(quat, dtype=torch.float32)),
        torch.tensor(quat, dtype=torch.float32),
    )
    y = n.normalize("other", torch.tensor(pos, dtype=torch.float32))  # default: limits
    assert torch.allclose(y.min(0).values, -torch.ones(3)) and torch.allclose(
        y.max(0).values, torch.ones(3)
    )
    x = torch.tensor(pos, dtype=torch.float32)
    assert torch.allclose(n.unnormalize("pos", n.normalize("pos", x)), x, atol=1e-5)


def test_bad_modes_are_errors():
    with pytest.raises(ValueError, match=r"identity for 'action'.*outside \[-1, 1\]"):
        LinearNormalizer().fit({"action": np.full((4, 7), 1.5)}, {"action": "identity"})
    with pytest.raises(ValueError, match="must be one of"):
        LinearNormalizer().fit({"action": np.zeros((4, 7))}, {"action": "zscore"})
    with pytest.raises(ValueError, match="neither an obs key nor 'action'"):
        DiffusionConfig(obs_keys=("robot0_eef_pos",), normalization={"robot0_eef_quat": "identity"})
