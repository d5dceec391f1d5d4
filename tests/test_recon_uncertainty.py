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


def test_point_factor_only_raises_the_sigma_of_points_that_disagree_with_themselves():
    rms = np.array([0.03, 0.03, 0.12, np.nan, 0.2])
    n = np.array([12, 4, 6, 0, 1])
    f = point_sigma_factor(rms, n, sigma0_px=0.03 / np.sqrt(2))
    # 12 sightings at the pooled level: s = rms·√(n/(2n−3)) ≈ σ0 → 1 (never below)
    assert f[0] == pytest.approx(np.sqrt(24 / 21), rel=1e-9)    # the dof correction only
    assert f[1] > 1.0                                  # 4 sightings: fewer dof, s above σ0
    assert f[2] == pytest.approx(0.12 * np.sqrt(6 / 9) / (0.03 / np.sqrt(2)), rel=1e-9)
    assert f[3] == 1.0 and f[4] == 1.0                 # unresolved / one sighting: left alone
