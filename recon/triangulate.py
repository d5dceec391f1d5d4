"""3D points in the water from rays through the cell: the paper's ray-distance least squares
(Eq. 28) and a refinement that minimises the reprojection error through the refracting walls.

Observations are flat arrays, one row per (image, point) sighting: ``image_index`` (M,),
``point_index`` (M,) in 0..P−1, pixels ``uv`` (M, 2). A point with fewer than ``min_rays``
usable sightings is unresolved: NaN, with a reason, never invented. Lengths mm, pixels px.

Why refine: ray distance is an error in mm at the point, but the measurement error is in
pixels, and one pixel spans more millimetres for a far camera than a near one; ray-distance LS
is therefore not the maximum-likelihood estimate (weighting rays by (px per mm)² helps; the
reprojection refinement is the right estimator, and gives each point's covariance).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from recon.camera import CameraModel, Pose
from recon.cell import CellQuadric
from recon.refraction import project_through_cell

_I3 = np.eye(3)


class RayTriangulation(NamedTuple):
    points: np.ndarray            # (P, 3) mm; NaN where unresolved
    n_rays: np.ndarray            # (P,) rays used
    rms_ray_distance: np.ndarray  # (P,) mm, RMS distance of the point from its rays
    reason: list                  # (P,) "" or why the point is unresolved


def ray_distance_triangulate(origins: np.ndarray, dirs: np.ndarray, point_index: np.ndarray,
                             n_points: int, weights: np.ndarray | None = None,
                             min_rays: int = 3, max_condition: float = 1e8) -> RayTriangulation:
    """Σ w (I − r rᵀ) P = Σ w (I − r rᵀ) C per point (paper Eq. 28), all points at once.

    ``origins``/``dirs`` (M, 3): a point on each ray and its direction (normalised here);
    rows with a non-finite origin or direction are ignored. ``weights`` (M,) optional, e.g.
    ``water_ray_weights`` (≈ (px per mm)², turning ray distance into image distance)."""
    o = np.asarray(origins, float)
    d = np.asarray(dirs, float)
    idx = np.asarray(point_index, int)
    w = np.ones(len(o)) if weights is None else np.asarray(weights, float)
    ok = np.all(np.isfinite(o), 1) & np.all(np.isfinite(d), 1) & np.isfinite(w) & (w > 0)
    o, d, idx, w = o[ok], d[ok], idx[ok], w[ok]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    M = w[:, None, None] * (_I3[None] - d[:, :, None] * d[:, None, :])
    S = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(S, idx, M)
    np.add.at(b, idx, np.einsum("mij,mj->mi", M, o))
    n = np.bincount(idx, minlength=n_points)
    reason = [""] * n_points
    good = n >= min_rays
    cond = np.full(n_points, np.inf)
    if good.any():
        cond[good] = np.linalg.cond(S[good])
    pts = np.full((n_points, 3), np.nan)
    solve = good & (cond < max_condition)
    if solve.any():
        pts[solve] = np.linalg.solve(S[solve], b[solve][:, :, None])[:, :, 0]
    for p in np.nonzero(~solve)[0]:
        reason[p] = (f"{n[p]} usable ray(s), need {min_rays}" if n[p] < min_rays
                     else f"rays nearly parallel (condition {cond[p]:.2g})")
    # distance of each ray from its point
    v = pts[idx] - o
    perp = v - (v * d).sum(1, keepdims=True) * d
    d2 = (perp * perp).sum(1)
    ssq = np.bincount(idx, weights=d2, minlength=n_points)
    rms = np.where(solve, np.sqrt(ssq / np.maximum(n, 1)), np.nan)
    return RayTriangulation(pts, n, rms, reason)


def water_ray_weights(camera_centres: np.ndarray, outer_points: np.ndarray,
                      inner_points: np.ndarray, points: np.ndarray, ns) -> np.ndarray:
    """Per-ray weights 1 / D², D the reduced (air-equivalent) distance from the camera to the
    point along its refracted path: |C−Q_out| + |Q_out−Q_in|·n_air/n_acrylic +
    |Q_in−P|·n_air/n_water. An image error of 1 px is ≈ D/f mm at the point (flat-interface,
    paraxial approximation; the walls' lens power is ignored), so these weights are ∝ (px/mm)²."""
    n_air, n_acr, n_w = ns
    D = (np.linalg.norm(outer_points - camera_centres, axis=1)
         + np.linalg.norm(inner_points - outer_points, axis=1) * n_air / n_acr
         + np.linalg.norm(points - inner_points, axis=1) * n_air / n_w)
    return 1.0 / (D * D)


# ----------------------------------------------------------------------------------------------
# Reprojection through the cell
# ----------------------------------------------------------------------------------------------
def _pixels_of_directions(camera: CameraModel, R: np.ndarray, dirs: np.ndarray):
    """Pixels (M, 2) of world directions seen from the camera centre, and d(pixel)/d(dir)
    (M, 2, 3). R (M, 3, 3) world → camera."""
    dc = np.einsum("mij,mj->mi", R, dirs)
    z = dc[:, 2]
    x, y = dc[:, 0] / z, dc[:, 1] / z
    k1, k2, k3, p1, p2 = camera.k1, camera.k2, camera.k3, camera.p1, camera.p2
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.column_stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy])
    dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    j11 = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
    j12 = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
    j22 = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
    Dd = np.stack([np.stack([camera.fx * j11, camera.fx * j12], -1),
                   np.stack([camera.fy * j12, camera.fy * j22], -1)], 1)  # (M, 2, 2)
    zero = np.zeros_like(z)
    Dn = np.stack([np.stack([1 / z, zero, -x / z], -1), np.stack([zero, 1 / z, -y / z], -1)], 1)
    return uv, Dd @ Dn @ R


class Linearisation(NamedTuple):
    """The sightings' reprojection through the cell at given points (``linearise``)."""
    points: np.ndarray        # (P, 3) mm, the points it was taken at (unresolved ones as given)
    r: np.ndarray             # (M, 2) residuals px
    J: np.ndarray             # (M, 2, 3) d(residual)/d(point) px/mm (0 where not valid)
    valid: np.ndarray         # (M,) a refracted path reaches the camera
    dirs: np.ndarray          # (M, 3) in-air directions (NaN where not valid; warm starts)

    def rows(self, mask: np.ndarray) -> "Linearisation":
        """The same at the sightings ``mask`` selects (points unchanged)."""
        return Linearisation(self.points, self.r[mask], self.J[mask], self.valid[mask],
                             self.dirs[mask])


class RefinedPoints(NamedTuple):
    points: np.ndarray        # (P, 3) mm; NaN where unresolved
    sigma: np.ndarray         # (P, 3) mm standard uncertainty (x, y, z)
    cov: np.ndarray           # (P, 3, 3) mm²
    rms_px: np.ndarray        # (P,) per-point reprojection RMS (px, 2D norm per sighting)
    n_obs: np.ndarray         # (P,) sightings used
    residuals_px: np.ndarray  # (M, 2) final reprojection residuals (NaN if unusable)
    cell: CellQuadric         # the cell (refined when fit_cell)
    reason: list              # (P,) "" or why the point is unresolved
    report: dict
    # the sightings at the points before unresolved ones are set to NaN (``start`` of a further
    # refinement from them, or ``rig_sensitivities``' base)
    linearisation: Linearisation | None = None
    # (P,) the image noise σ0 (px) each point's ``cov`` was scaled by: its group's (``groups``)
    # or the pooled one
    sigma0_px: np.ndarray | None = None


def refine_through_cell(points0: np.ndarray, image_index: np.ndarray, point_index: np.ndarray,
                        uv: np.ndarray, camera: CameraModel, poses: Sequence[Pose],
                        cell: CellQuadric, ns, sigma_px: float | None = None,
                        max_iterations: int = 10, tol_mm: float = 1e-5, min_rays: int = 3,
                        huber_px: float | None = None, fit_cell: bool = False,
                        cell_prior: tuple[np.ndarray, np.ndarray] | None = None,
                        z_ref_mm: float | None = None,
                        start: Linearisation | None = None,
                        groups: np.ndarray | None = None) -> RefinedPoints:
    """Gauss–Newton on the reprojection error through both walls, all points at once (3×3
    systems per point; with ``fit_cell`` also the cell's 7 parameters, Schur-eliminating the
    points). The forward model is ``project_through_cell`` (exact refraction); its Jacobian with
    respect to each point comes from the implicit-function theorem, the cell's by finite
    differences.

    ``sigma_px``: the image noise; None estimates it from the residuals (one value for all, or
    one per group of points if ``groups`` (P,) int labels them, e.g. by target kind: a sheet's
    X-corners and marker corners are located to different precision, and a pooled σ0 gives the
    more precise kind the other's σ). Groups change only the covariance (each point's sightings
    carry one weight: its estimate is the same), except with ``fit_cell``, where the cell's
    covariance takes each sighting at its group's σ0.
    ``huber_px``: robust Huber weighting of sightings beyond this many pixels.
    ``cell_prior``: (params (7,), covariance (7, 7)) in the gauge of ``z_ref_mm`` (default the
    cell's centre height), e.g. from ``fit_cell_quadric``'s report; recommended with
    ``fit_cell`` (the membrane alone constrains the wall weakly).

    Stops when no point moves by more than ``tol_mm``; that last step is applied to the
    residuals to first order instead of tracing again (Gauss–Newton converges quadratically
    here: from a 5e-3 mm step the next is < 1e-6 mm, from 6e-7 mm < 3e-9 mm, the forward model's
    own noise, on the rendered sets; the residuals' error is second order in the step). ``start``:
    a ``Linearisation`` of these sightings at ``points0`` with this cell and ``ns`` (e.g. an
    earlier result's, ``.rows(kept)``), used for the first iteration instead of tracing again;
    ignored unless its points are ``points0``."""
    X = np.array(points0, float)
    P = len(X)
    img = np.asarray(image_index, int)
    pidx = np.asarray(point_index, int)
    uv = np.asarray(uv, float)
    M = len(uv)
    Rs = np.stack([np.asarray(p.R, float) for p in poses])[img]
    Cs = np.stack([np.asarray(p.centre, float) for p in poses])[img]
    z_ref = float(cell.centre[2]) if z_ref_mm is None else float(z_ref_mm)
    c_params = cell.params(z_ref)
    cur_cell = cell.with_params(c_params, z_ref) if fit_cell else cell
    obs_ok = np.all(np.isfinite(uv), 1)
    dirs = None
    reason = [""] * P
    n_iter = 0
    converged = False
    h_cell = 1e-4 * _param_scales(cell)
    lin = None
    if (start is not None and not fit_cell and len(start.r) == M
            and np.array_equal(start.points, X, equal_nan=True)):
        lin = start
        dirs = start.dirs
    for n_iter in range(1, max_iterations + 1):
        if lin is None:
            lin = Linearisation(X.copy(), *linearise(X[pidx], uv, camera, Rs, Cs, cur_cell, ns, dirs))
        _, r, J, valid, dirs = lin
        use = valid & obs_ok & np.all(np.isfinite(X[pidx]), 1)
        w = np.ones(M)
        if huber_px is not None:
            e = np.linalg.norm(r, axis=1)
            w = np.where(e > huber_px, huber_px / np.maximum(e, 1e-12), 1.0)
        w = np.where(use, w, 0.0)
        r0 = np.where(use[:, None], r, 0.0)
        J0 = np.where(use[:, None, None], J, 0.0)
        Hpp, gp, n_obs = accumulate_normals(J0, r0, w, pidx, P)
        ok = (n_obs >= min_rays) & np.all(np.isfinite(X), 1)
        Hpp_ok = np.where(ok[:, None, None], Hpp, _I3)
        Hinv = np.linalg.inv(Hpp_ok)
        if fit_cell:
            Jc = _cell_jacobian(X[pidx], camera, Rs, Cs, cur_cell, ns, dirs, z_ref, h_cell, r, uv)
            Jc = np.where(use[:, None, None], Jc, 0.0) * np.sqrt(w)[:, None, None]
            Jw = J0 * np.sqrt(w)[:, None, None]
            rw = r0 * np.sqrt(w)[:, None]
            Hpc = np.zeros((P, 3, 7))
            np.add.at(Hpc, pidx, np.einsum("mki,mkj->mij", Jw, Jc))
            Hcc = np.einsum("mki,mkj->ij", Jc, Jc)
            gc = np.einsum("mki,mk->i", Jc, rw)
            p_now = cur_cell.params(z_ref)
            if cell_prior is not None:
                Wp = np.linalg.inv(np.asarray(cell_prior[1], float))
                Hcc = Hcc + Wp
                gc = gc + Wp @ (p_now - np.asarray(cell_prior[0], float))
            Hpc = np.where(ok[:, None, None], Hpc, 0.0)
            gp = np.where(ok[:, None], gp, 0.0)
            HinvHpc = Hinv @ Hpc
            S = Hcc - np.einsum("pki,pkj->ij", Hpc, HinvHpc)
            rhs = gc - np.einsum("pki,pk->i", HinvHpc, gp)
            D = np.sqrt(np.maximum(np.diag(S), 1e-300))
            dc = -np.linalg.solve(S / np.outer(D, D), rhs / D) / D
            dX = -np.einsum("pij,pj->pi", Hinv, gp + np.einsum("pij,j->pi", Hpc, dc))
            cur_cell = cur_cell.with_params(p_now + dc, z_ref)
            cell_step = np.max(np.abs(dc) / _param_scales(cell))
        else:
            dX = -np.einsum("pij,pj->pi", Hinv, gp)
            cell_step = 0.0
        dX[~ok] = 0.0
        X = X + dX
        if np.nanmax(np.abs(dX), initial=0.0) < tol_mm and cell_step < tol_mm:
            converged = True
            if not fit_cell:     # the last, small step to first order (the cell's: trace again)
                lin = Linearisation(X.copy(), r + np.einsum("mki,mi->mk", J, dX[pidx]), J, valid, dirs)
            break
        lin = None
    # final residuals, covariance
    if lin is None or fit_cell:
        lin = Linearisation(X.copy(), *linearise(X[pidx], uv, camera, Rs, Cs, cur_cell, ns, dirs))
    _, r, J, valid, dirs = lin
    use = valid & obs_ok & np.all(np.isfinite(X[pidx]), 1)
    r0 = np.where(use[:, None], r, 0.0)
    J0 = np.where(use[:, None, None], J, 0.0)
    Hpp, _, n_obs = accumulate_normals(J0, r0, np.where(use, 1.0, 0.0), pidx, P)
    ok = (n_obs >= min_rays) & np.all(np.isfinite(X), 1)
    e2 = (r0 * r0).sum(1)
    ssq = np.bincount(pidx, weights=e2, minlength=P)
    rms = np.where(ok, np.sqrt(ssq / np.maximum(n_obs, 1)), np.nan)
    n_unknown = 3 * int(ok.sum()) + (7 if fit_cell else 0)
    dof = 2 * int(use[ok[pidx]].sum()) - n_unknown
    s_post = float(np.sqrt(e2[use & ok[pidx]].sum() / dof)) if dof > 0 else np.nan
    s = s_post if sigma_px is None else float(sigma_px)
    s_point = np.full(P, s)
    by_group = {}
    if groups is not None and sigma_px is None:
        g = np.asarray(groups, int)
        for label in np.unique(g[ok]):
            here = ok & (g == label)
            dof_g = 2 * int(use[here[pidx]].sum()) - 3 * int(here.sum())
            if dof_g >= 10:      # too few degrees of freedom: the pooled value stays
                s_point[here] = np.sqrt(e2[use & here[pidx]].sum() / dof_g)
                by_group[int(label)] = float(s_point[here][0])
    Hinv = np.linalg.inv(np.where(ok[:, None, None], Hpp, _I3))
    cov = (s_point * s_point)[:, None, None] * Hinv
    if fit_cell:
        # each sighting at its point's σ0: weighted normal equations (W = 1/σ0²)
        wt = 1.0 / (s_point * s_point)
        Jc = _cell_jacobian(X[pidx], camera, Rs, Cs, cur_cell, ns, dirs, z_ref, h_cell, r, uv)
        Jc = np.where(use[:, None, None], Jc, 0.0)
        Hpc = np.zeros((P, 3, 7))
        np.add.at(Hpc, pidx, np.einsum("mki,mkj->mij", J0, Jc))
        Hpc = np.where(ok[:, None, None], Hpc, 0.0) * wt[:, None, None]
        Hcc = np.einsum("mki,mkj,m->ij", Jc, Jc, np.where(use, wt[pidx], 0.0))
        if cell_prior is not None:
            Hcc = Hcc + np.linalg.inv(np.asarray(cell_prior[1], float))
        HinvW = cov                       # (Hpp / σ0²)⁻¹
        HinvHpc = HinvW @ Hpc
        Sinv = np.linalg.inv(Hcc - np.einsum("pki,pkj->ij", Hpc, HinvHpc))
        cov = cov + HinvHpc @ Sinv @ np.swapaxes(HinvHpc, 1, 2)
        cell_cov = Sinv
    X[~ok] = np.nan
    cov[~ok] = np.nan
    n_given = np.bincount(pidx, weights=obs_ok.astype(float), minlength=P).astype(int)
    for p in np.nonzero(~ok)[0]:
        reason[p] = (f"seen in {n_given[p]} image(s), {n_obs[p]} usable through the cell; "
                     f"need {min_rays}")
    res = np.where(use[:, None], r, np.nan)
    report = {"iterations": n_iter, "converged": converged, "sigma_px_posterior": s_post,
              "sigma_px_used": s, "sigma_px_by_group": by_group,
              "n_sightings_used": int(use.sum()),
              "n_sightings_unusable": int((~use).sum()), "n_resolved": int(ok.sum()),
              "rms_px": float(np.sqrt(np.nanmean((res * res).sum(1)))),
              "fit_cell": fit_cell}
    if fit_cell:
        report["cell_params"] = cur_cell.params(z_ref).tolist()
        report["cell_sigma"] = np.sqrt(np.diag(cell_cov)).tolist()
        report["z_ref_mm"] = z_ref
    sigma = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return RefinedPoints(X, sigma, cov, rms, n_obs, res, cur_cell, reason, report, lin, s_point)


def _param_scales(cell: CellQuadric) -> np.ndarray:
    """Parameter changes that move the wall by ~1 mm over ±150 mm (finite-difference steps and
    convergence test)."""
    r, L = np.sqrt(cell.C), 150.0
    return np.array([2 * r / L ** 2, 2 * r / L, 2 * r, 1.0, 1.0, 1.0 / L, 1.0 / L])


def linearise(Xo, uv, camera, Rs, Cs, cell, ns, dirs0, with_jacobian: bool = True):
    """Residuals (M, 2) px, d(residual)/d(point) (M, 2, 3) (None unless ``with_jacobian``),
    valid (M,), in-air directions."""
    good = np.all(np.isfinite(Xo), 1)
    d0 = None
    if dirs0 is not None:
        d0 = np.where(np.all(np.isfinite(dirs0), 1)[:, None], dirs0, Xo - Cs)
    Xs = np.where(good[:, None], Xo, Cs + 1.0)  # placeholder rows, flagged invalid below
    pr = project_through_cell(Xs, Cs, cell, ns, dirs0=d0, with_jacobian=with_jacobian)
    valid = pr.valid & good
    dirs = np.where(valid[:, None], pr.dirs_air, np.nan)
    d_safe = np.where(valid[:, None], pr.dirs_air, np.einsum("mji,mj->mi", Rs, np.tile([0, 0, 1.0], (len(Rs), 1))))
    pix, Jd = _pixels_of_directions(camera, Rs, d_safe)
    if not with_jacobian:
        return pix - uv, None, valid, dirs
    J = Jd @ np.where(valid[:, None, None], pr.ddir_dpoint, 0.0)
    return pix - uv, J, valid, dirs


def accumulate_normals(J, r, w, pidx, P):
    """Per-point normal equations of weighted sightings: (P, 3, 3) Σ wJᵀJ, (P, 3) Σ wJᵀr, counts."""
    Hpp = sum_rows(w[:, None, None] * np.einsum("mki,mkj->mij", J, J), pidx, P)
    gp = sum_rows(w[:, None] * np.einsum("mki,mk->mi", J, r), pidx, P)
    n = np.bincount(pidx, weights=(w > 0).astype(float), minlength=P).astype(int)
    return Hpp, gp, n


def sum_rows(values: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """Σ of the rows of ``values`` (M, …) per ``index`` (M,) in 0..n−1: ``np.add.at`` into
    zeros, in the same order, by one ``np.bincount`` per component (several times faster)."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(index, weights=flat[:, j], minlength=n) for j in range(flat.shape[1])], 1)
    return out.reshape((n,) + values.shape[1:])


def _cell_jacobian(Xo, camera, Rs, Cs, cell, ns, dirs, z_ref, h, r, uv):
    """d(residual)/d(cell parameters) (M, 2, 7) by forward differences, warm-started."""
    p = cell.params(z_ref)
    Jc = np.zeros((len(Xo), 2, 7))
    good = np.all(np.isfinite(Xo), 1) & np.all(np.isfinite(dirs), 1)
    Xs = np.where(good[:, None], Xo, Cs + 1.0)
    for k in range(7):
        pk = p.copy()
        pk[k] += h[k]
        ck = cell.with_params(pk, z_ref)
        pr = project_through_cell(Xs, Cs, ck, ns, dirs0=np.where(good[:, None], dirs, Xs - Cs))
        ok = pr.valid & good
        d = np.where(ok[:, None], pr.dirs_air, np.einsum("mji,mj->mi", Rs, np.tile([0, 0, 1.0], (len(Rs), 1))))
        pix, _ = _pixels_of_directions(camera, Rs, d)
        Jc[:, :, k] = np.where(ok[:, None], (pix - uv - r) / h[k], 0.0)
    return Jc
