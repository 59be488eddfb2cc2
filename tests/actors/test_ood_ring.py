"""rho'_0's ring (issue 40): OOD starts lie between rho_0's placement box and the box scaled,
uniformly over the ring's area, and none inside rho_0's box (scaling the offset alone left
about 1/scale^2 of them there: 44 % at x1.5)."""

from __future__ import annotations

import numpy as np
import pytest

from actors.sim.reset_skills import ring_offset


@pytest.mark.parametrize("scale", [1.5, 3.0])
def test_ring_offsets_are_out_of_rho0_and_uniform_over_the_ring(scale: float) -> None:
    lo, hi = np.array([-0.03, -0.02]), np.array([0.03, 0.04])  # an off-centre box too
    rng = np.random.default_rng(0)
    draws = rng.uniform(lo, hi, size=(20_000, 2))
    moved = np.array([ring_offset(o, lo, hi, scale) for o in draws])
    half = np.where(moved >= 0, hi, -lo)
    r = np.max(np.abs(moved) / half, axis=1)  # the box "radius": 1 on rho_0's edge
    assert r.min() >= 1.0 - 1e-9 and r.max() <= scale + 1e-9
    inside_before = np.mean(np.max(np.abs(scale * draws) / np.where(draws >= 0, hi, -lo), 1) < 1)
    assert inside_before == pytest.approx(1 / scale**2, abs=0.02)  # what scaling alone gave
    # uniform over the ring's area: the share within radius q is (q^2 - 1) / (scale^2 - 1)
    for q in (1 + (scale - 1) / 3, 1 + 2 * (scale - 1) / 3):
        want = (q**2 - 1) / (scale**2 - 1)
        assert np.mean(r <= q) == pytest.approx(want, abs=0.015), q
    # each start keeps its draw's direction
    cos = np.sum(moved * draws, 1) / (np.linalg.norm(moved, axis=1) * np.linalg.norm(draws, axis=1))
    assert cos.min() > 1 - 1e-9


def test_a_scale_that_is_not_out_of_distribution_is_refused() -> None:
    lo, hi = np.array([-0.03, -0.03]), np.array([0.03, 0.03])
    for scale in (1.0, 0.5):
        with pytest.raises(ValueError, match="scale > 1"):
            ring_offset(np.zeros(2), lo, hi, scale)
    with pytest.raises(ValueError, match="do not contain the reference"):
        ring_offset(np.zeros(2), np.array([0.01, -0.03]), hi, 2.0)
