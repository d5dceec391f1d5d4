"""The surface fit's basis: cubic B-splines in s (height along the axis) × a Fourier series in θ.

A radius ``r(θ, s) = Σ c_km B_k(s) F_m(θ)`` is linear in its coefficients: ``design`` gives the
rows of the least-squares problem (or of a derivative), ``evaluate`` the radius at scattered
points. ``band_columns`` adds a shear band's smooth step of horizontal slip. Lengths mm, angles
radians.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import BSpline


def _fourier(theta: np.ndarray, M: int, d: int = 0) -> np.ndarray:
    """[1, cos θ, sin θ, …, cos Mθ, sin Mθ] and its d-th derivative (N × (2M+1))."""
    theta = np.asarray(theta, float).ravel()
    cols = [np.ones_like(theta) if d == 0 else np.zeros_like(theta)]
    for m in range(1, M + 1):
        c, s = np.cos(m * theta), np.sin(m * theta)
        k = m ** d
        cols += [(c, -s, -c, s)[d % 4] * k, (s, c, -s, -c)[d % 4] * k]
    return np.column_stack(cols)


def _bspline(s: np.ndarray, knots: np.ndarray, d: int = 0) -> np.ndarray:
    n = len(knots) - 4
    spl = BSpline(knots, np.eye(n), 3, extrapolate=True)
    if d:
        spl = spl.derivative(d)
    return spl(np.asarray(s, float).ravel())


def design(theta, s, knots, M, ds=0, dth=0) -> np.ndarray:
    """Rows B_k^(ds)(s) F_m^(dth)(θ) at N scattered points: N × (n_s · (2M+1)), k major."""
    B, F = _bspline(s, knots, ds), _fourier(theta, M, dth)
    return (B[:, :, None] * F[:, None, :]).reshape(len(B), -1)


def evaluate(theta, s, knots, M, coef, ds=0, dth=0) -> np.ndarray:
    """Σ c_km B_k^(ds)(s) F_m^(dth)(θ) at scattered points (any shape, broadcast)."""
    theta, s = np.broadcast_arrays(np.asarray(theta, float), np.asarray(s, float))
    B, F = _bspline(s, knots, ds), _fourier(theta, M, dth)
    C = np.asarray(coef).reshape(B.shape[1], F.shape[1])
    return np.einsum("if,if->i", B @ C, F).reshape(theta.shape)


def _smooth_step(x: np.ndarray) -> np.ndarray:
    t = np.clip(0.5 * (x + 1.0), 0.0, 1.0)
    return t * t * t * (t * (6 * t - 15) + 10)


def band_columns(theta, s, rho, band) -> np.ndarray:
    """Radial effect of a horizontal slip (x, y) of the soil above the plane
    s = s0 + gx·x + gy·y, across a band of the given half width: S(d/w)·(cos θ, sin θ)."""
    s0, gx, gy, w = band
    theta, s, rho = np.broadcast_arrays(*(np.asarray(v, float) for v in (theta, s, rho)))
    c, sn = np.cos(theta), np.sin(theta)
    dist = (s - s0 - rho * (gx * c + gy * sn)) / np.sqrt(1.0 + gx * gx + gy * gy)
    S = _smooth_step(dist / w)
    return np.stack([S * c, S * sn], axis=-1)


def uniform_knots(lo: float, hi: float, n_intervals: int) -> np.ndarray:
    """Clamped cubic knots on [lo, hi] with ``n_intervals`` equal intervals."""
    inner = np.linspace(lo, hi, n_intervals + 1)
    return np.concatenate([[lo] * 3, inner, [hi] * 3])
