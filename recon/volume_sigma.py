"""The soil volume's standard uncertainty from a surface fit's normal equations.

Two parts, both linearised about the fit: the points' own errors propagated through the
least-squares solution (``points_volume_sigma``), and the surface model's sampling error, a
grouped jackknife over the membrane points (``jackknife_volume_sigma``): how much the volume
depends on which points happen to be measured (a band or bulge the rows do not resolve).
The fit's unknowns are the radius coefficients, then the shear band's 2 (when modelled).
"""
from __future__ import annotations

import numpy as np

from recon.surface_basis import band_columns, design_grid_adjoint
from recon.surface_model import SurfaceModel
from recon.targets import TargetLayout
from recon.volume import volume_quadrature


def volume_gradient(model: SurfaceModel, n_unknowns: int, nodes_per_interval: int = 8) -> np.ndarray:
    """∂V/∂(fit unknowns) (n_unknowns,), V = ∫∫ r_in²/2 dθ ds on soil_volume's quadrature, with
    ∂r_in/∂r_out from the thickness quadratic at fixed membrane strain (the tilted ends' wedges,
    a second-order term, left out). Unknowns: the radius coefficients, then the band's 2."""
    th, sq, ws = volume_quadrature(model, None, nodes_per_interval)
    n_theta = len(th)
    # on the grid sq × th: the design's columns summed with these weights (Bᵀ W F)
    r = model.outer_radius_grid(th, sq)
    r_in = model.soil_radius_grid(th, sq)
    dr_in = r_in / np.maximum(2 * r_in - r, 1e-9)      # d r_in / d r_out at fixed q
    w = ws[:, None] * (2 * np.pi / n_theta) * r_in * dr_in
    g = design_grid_adjoint(w, th, sq, model.knots, model.order)
    if model.band is not None:
        T, S = np.meshgrid(th, sq)
        cols = band_columns(T, S, model.R0_mm + model.t0_mm, model.band)
        g = np.concatenate([g, np.einsum("st,stj->j", w, cols)])
    return g if len(g) == n_unknowns else np.pad(g, (0, n_unknowns - len(g)))


def _volume_sensitivities(model: SurfaceModel, A, keep, lhs, grad=None) -> np.ndarray:
    """∂V/∂ρ_i (mm²) for every membrane point (0 where left out): V moves by this per mm of a
    point's radius, through the least-squares solution sol = lhs⁻¹(Aᵀρ + …). ``grad``: the
    ``volume_gradient`` if already computed."""
    grad = volume_gradient(model, lhs.shape[0]) if grad is None else grad
    return np.where(keep, A @ np.linalg.solve(lhs, grad), 0.0)


def point_volume_gradient(model: SurfaceModel, mem, A, keep, lhs, theta, points,
                          layout: TargetLayout, grad=None) -> dict[str, np.ndarray]:
    """∂V/∂X (mm², global) of every point the volume depends on, linearised about the fit:
    a membrane point through its radius (∂V/∂ρ_i along its radial direction), an end ring's
    marker through its face's height (∓ face area / markers, along the axis; spread over its
    four corners when they are in ``points``, the centre being their mean). The volume's
    response to any small shift of the points is then Σ ∂V/∂X_i · δX_i (shared errors: the rig
    file's refraction model, a detector's common bias)."""
    g = _volume_sensitivities(model, A, keep, lhs, grad)
    er = np.cos(theta)[:, None] * model.e1 + np.sin(theta)[:, None] * model.e2
    grad = {t.key: g[i] * er[i] for i, t in enumerate(mem) if keep[i] and g[i] != 0.0}
    for ring, face, sign in ((layout.pedestal, model.bottom, -1.0), (layout.cap, model.top, 1.0)):
        keys = [f"marker:{i}" for i in ring.ids if f"marker:{i}" in points]
        if not keys or not face.measured:
            continue
        gk = sign * np.pi * (face.ring_radius_mm - model.t0_mm) ** 2 / len(keys) * model.axis_dir
        for k in keys:
            corners = [f"{k}:{c}" for c in range(4)]
            if all(c in points for c in corners):
                grad.update({c: gk / 4 for c in corners})
            else:
                grad[k] = gk
    return grad


def points_volume_sigma(gradient: dict[str, np.ndarray], sigma: dict[str, np.ndarray]) -> float:
    """σ of the volume from independent point errors: √Σ_i Σ_axes (∂V/∂X_i · σ_i)² over the points
    of ``point_volume_gradient`` that have a σ (mm per global axis): a membrane point through its
    radius, an end ring's markers through their face's height (the mean of their centres along
    the axis; a centre's σ from its four corners' gives the same figure)."""
    var = 0.0
    for k, g in gradient.items():
        s = sigma.get(k)
        if s is not None and np.all(np.isfinite(s)):
            var += float(np.sum((g * np.asarray(s, float)) ** 2))
    return float(np.sqrt(var))


def jackknife_volume_sigma(model: SurfaceModel, A, rho, keep, lhs, rhs, folds: int,
                           grad=None) -> float:
    """Grouped jackknife of the volume: √((K−1)/K Σ (V_k − V̄)²) over K refits, each without one
    fold of the kept membrane points (folds drawn by a fixed-seed permutation, so the figure is
    reproducible). Each refit downdates the final normal equations (end constraints, marker
    corrections and material map those of the full fit) and its volume is linearised about the
    full fit's (the refits move the surface by micrometres)."""
    idx = np.flatnonzero(keep)
    K = min(folds, len(idx))
    if K < 2:
        return float("nan")
    order = np.random.default_rng(len(idx)).permutation(idx)
    grad = volume_gradient(model, lhs.shape[0]) if grad is None else grad
    sol = np.linalg.solve(lhs, rhs)
    dv = []
    for f in range(K):
        rows = order[f::K]
        Af = A[rows]
        dv.append(grad @ (np.linalg.solve(lhs - Af.T @ Af, rhs - Af.T @ rho[rows]) - sol))
    v = np.asarray(dv)
    return float(np.sqrt((K - 1) / K * np.sum((v - v.mean()) ** 2)))
