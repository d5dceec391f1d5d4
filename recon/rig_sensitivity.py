"""How the water points depend on the rig file's refraction model: wall thickness and indices.

The triangulation holds the rig file's wall thickness (mm) and refractive indices fixed. A lab
knows them to a tolerance only (a catalogue wall ± a few 0.01 mm, n_acrylic = 1.49 from a
handbook where a grade may be 1.489–1.492, n_water with the cell's temperature), and every
water point moves when they change: for the 6.5″ cell ≈ 0.006 % of the volume per 0.001 of
n_acrylic, 0.1 % per 0.001 of n_water, 0.13 % per mm of wall, and even n_air matters (1.0003
for 1.000277 moved the steel cylinder's volume +0.003 %). The points' own σ cannot show this — it moves all points
together and leaves almost no residual — so it is propagated separately, from these
sensitivities and the tolerances the rig file states (``CellNominal.*_sigma``).

One linearisation of the refined solution: for each parameter p, the residuals' derivative
r_p (forward difference), and with the points eliminated (Schur complement)
dX_i/dp = −H_i⁻¹ Σ_j J_ijᵀ r_p,ij per point; the same system gives the wall thickness the
sightings prefer (one Gauss–Newton step in the wall, ``WallCheck``). Lengths mm, pixels px.
"""
from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple, Sequence

import numpy as np

from recon.camera import CameraModel, Pose
from recon.cell import CellQuadric
from recon.triangulate import Linearisation, accumulate_normals, linearise, sum_rows

# parameter → forward-difference step (its unit: mm for the wall, 1 for the indices)
RIG_PARAMETERS = {"wall_mm": 0.05, "n_acrylic": 1e-3, "n_water": 1e-3, "n_air": 1e-4}


class WallCheck(NamedTuple):
    wall_mm: float          # the wall thickness the water sightings fit best (one Gauss–Newton step)
    sigma_mm: float         # its standard uncertainty from the residuals
    nominal_mm: float       # the rig file's
    n_sightings: int


class RigSensitivity(NamedTuple):
    wall: WallCheck
    point_shift: dict[str, np.ndarray]   # parameter → (P, 3) dX/dp (mm per unit of p); 0 rows
                                         # for points not resolved


def _perturbed(cell: CellQuadric, ns, name: str, h: float):
    if name == "wall_mm":
        return replace(cell, wall_mm=cell.wall_mm + h), ns
    return cell, ns._replace(**{name: getattr(ns, name) + h})


def rig_sensitivities(points: np.ndarray, image_index: np.ndarray, point_index: np.ndarray,
                      uv: np.ndarray, camera: CameraModel, poses: Sequence[Pose],
                      cell: CellQuadric, ns, sigma_px: float,
                      base: Linearisation | None = None) -> RigSensitivity:
    """The refined points' sensitivities to the wall thickness and the refractive indices, and
    the wall thickness the sightings prefer. ``points`` (P, 3) the refined points, sightings as
    for ``triangulate.refine_through_cell``, ``ns`` the RefractiveIndices used, ``sigma_px`` the
    image noise (for the wall's uncertainty). ``base``: the sightings' linearisation at these
    points with this cell and ``ns`` (``RefinedPoints.linearisation``), instead of tracing again;
    its rows at unresolved (NaN) points are not used.

    A wall entered wrong in the rig file leaves every ray slightly misplaced: the rays of a target
    still nearly meet (median residual 0.054 → 0.061 px for a wall 1.65 mm thin), but summed over
    all targets the residuals are least near the true wall."""
    X = np.asarray(points, float)
    img = np.asarray(image_index, int)
    pidx = np.asarray(point_index, int)
    uv = np.asarray(uv, float)
    Rs = np.stack([np.asarray(p.R, float) for p in poses])[img]
    Cs = np.stack([np.asarray(p.centre, float) for p in poses])[img]
    finite = np.all(np.isfinite(X), 1)
    if base is not None and len(base.r) == len(uv) and np.array_equal(
            base.points[finite], X[finite]):
        _, r, J, valid, dirs = base
        valid = valid & finite[pidx]
    else:
        r, J, valid, dirs = linearise(X[pidx], uv, camera, Rs, Cs, cell, ns, None)
    use = valid & np.all(np.isfinite(uv), 1)
    r_p = {}
    for name, h in RIG_PARAMETERS.items():
        c_h, ns_h = _perturbed(cell, ns, name, h)
        r_h, _, valid_h, _ = linearise(X[pidx], uv, camera, Rs, Cs, c_h, ns_h, dirs,
                                       with_jacobian=False)
        use &= valid_h
        r_p[name] = (r_h - r) / h                                       # (M, 2) px per unit
    r0 = np.where(use[:, None], r, 0.0)
    J0 = np.where(use[:, None, None], J, 0.0)
    P = len(X)
    Hpp, gp, n = accumulate_normals(J0, r0, use.astype(float), pidx, P)
    ok = (n >= 3) & np.all(np.isfinite(X), 1)
    Hinv = np.linalg.inv(np.where(ok[:, None, None], Hpp, np.eye(3)))
    gp[~ok] = 0.0
    shift, Hpw_wall, Jw = {}, None, None
    for name, Jp in r_p.items():
        Jp = np.where(use[:, None], Jp, 0.0)
        Hpw = sum_rows(np.einsum("mki,mk->mi", J0, Jp), pidx, P)
        Hpw[~ok] = 0.0
        shift[name] = -np.einsum("pij,pj->pi", Hinv, Hpw)
        if name == "wall_mm":
            Hpw_wall, Jw = Hpw, Jp
    S = float(np.sum(Jw * Jw) - np.einsum("pi,pij,pj->", Hpw_wall, Hinv, Hpw_wall))
    g = float(np.sum(Jw * r0) - np.einsum("pi,pij,pj->", Hpw_wall, Hinv, gp))
    if S > 0:
        wall = WallCheck(cell.wall_mm - g / S, float(sigma_px) / np.sqrt(S), cell.wall_mm,
                         int(use.sum()))
    else:
        wall = WallCheck(float("nan"), float("nan"), cell.wall_mm, int(use.sum()))
    return RigSensitivity(wall, shift)


def wall_thickness_check(points, image_index, point_index, uv, camera, poses, cell, ns,
                         sigma_px: float) -> WallCheck:
    """Which wall thickness do the water sightings prefer? (``rig_sensitivities``' wall.)"""
    return rig_sensitivities(points, image_index, point_index, uv, camera, poses, cell, ns,
                             sigma_px).wall
