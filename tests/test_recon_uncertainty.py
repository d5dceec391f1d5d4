"""recon.uncertainty: the rigid rings' check of the points' σ, and the per-sighting noise model."""
from __future__ import annotations

import numpy as np
import pytest

from recon.uncertainty import point_sigma_factor, pooled, ring_circle_check


def ring(n=16, radius=36.0, tilt_rad=0.01):
    """A circle of markers in a plane tilted about the y axis."""
    th = 2 * np.pi * np.arange(n) / n
    p = np.stack([radius * np.cos(th), radius * np.sin(th), np.zeros(n)], 1)
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    return p @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T + [0.5, -0.3, 100.0]


@pytest.mark.parametrize("true_over_stated", [1.0, 2.0, 4.0])
def test_ring_check_recovers_how_far_the_stated_sigma_is_off(true_over_stated):
    rng = np.random.default_rng(5)
    stated = np.full((16, 3), 0.002)
    factors = []
    for _ in range(200):
        pts = ring() + rng.normal(0, 0.002 * true_over_stated, (16, 3))
        factors.append(ring_circle_check(pts, stated).factor)
    # one 16-marker ring: 26 degrees of freedom, so one check is good to ~±14 %
    assert np.median(factors) == pytest.approx(true_over_stated, rel=0.06)
    assert np.std(factors) / true_over_stated < 0.2


def test_pooled_rings_and_too_few_markers():
    a = ring_circle_check(ring() + np.random.default_rng(1).normal(0, 0.002, (16, 3)), np.full((16, 3), 0.001))
    b = ring_circle_check(ring(), np.full((16, 3), 0.001))                 # a perfect ring: factor 0
    assert b.factor == pytest.approx(0.0, abs=1e-6)
    p = pooled([a, b])
    assert b.factor < p.factor < a.factor and p.n == 32
    assert np.isnan(ring_circle_check(ring(5), np.full((5, 3), 0.001)).factor)
    assert np.isnan(pooled([]).factor)


def test_point_factor_is_1_for_points_at_the_pooled_noise_and_grows_for_those_above_it():
    """Residuals drawn at the pooled σ0 (with the 3 dof a point's fit takes) give factors near 1
    whatever the ray count; a point 3× noisier than the pool gets ≈ 3; none is below 1."""
    rng = np.random.default_rng(4)
    s0 = 0.03
    for n in (4, 8, 16):
        # residuals of a 3-parameter fit to n 2D sightings: 2n − 3 dof of noise s0
        rms = np.sqrt(rng.chisquare(2 * n - 3, 4000) * s0 ** 2 / n)
        f = point_sigma_factor(rms, np.full(4000, n), s0)
        assert f.min() >= 1.0
        assert np.median(f) == pytest.approx(1.0, abs=0.1)
        f3 = point_sigma_factor(3 * rms, np.full(4000, n), s0)
        assert np.median(f3) == pytest.approx(3.0 * np.sqrt((2 * n - 3 - 0.67) / (2 * n - 3)), rel=0.08)
    nan = point_sigma_factor(np.array([np.nan, 0.2]), np.array([0, 1]), s0)
    assert list(nan) == [1.0, 1.0]                   # unresolved / one sighting: left alone
