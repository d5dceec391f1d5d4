"""Camera poses and cell-sticker coordinates by sparse bundle adjustment (issue 3, step 3).

In-air observations only: the corners of the control markers on the load-frame posts (known 3D
corners: they fix the frame and the scale) and the corners of the cell stickers (tie points,
unknown 3D). Each sticker corner is its own tie point: the corners lie on the wall, while a
sticker's centre lies a chord sagitta (~0.07 mm) inside it. Membrane, pedestal and cap markers
are in water and never enter. An in-air target whose line of sight crosses the cell is
refracted and is excluded (``excluded_refracted``); a sticker on the far side of the cell is
excluded by the same test.

The solver is Levenberg–Marquardt on the reprojection error with a robust loss applied by
iteratively reweighted normal equations, analytic Jacobians (pose 6 + point 3 per observation)
and the points eliminated by the Schur complement, so each step solves a 6n × 6n system
(n images). Gross outliers (> 6 σ) are rejected and the adjustment repeated; then each marker
gets its own variance per image coordinate from its residuals (detection noise differs between
markers and between u and v) and the last solve is weighted by them. The covariance is
(JᵀWJ)⁻¹ σ₀² from the same Schur structure. Units: mm, px; rotations in the camera frame:
``R ← exp([ω]×) R``.

Speed: every step is vectorised over observations; the dense parts are 6n × 6n. On a loaded
machine multi-threaded BLAS spin-waits (5× slower here): run with OPENBLAS_NUM_THREADS=1 where
the cores are already busy (e.g. beside a detection pool).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular

from recon.camera import CameraModel, Pose
from recon.observations import ImageDetections
from recon.rig import CellNominal
from recon.targets import TargetLayout

LOSSES = ("linear", "soft_l1", "huber", "cauchy")
CellCrossing = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class BundleResult:
    poses: list[Pose | None]          # per image (position in ``detections``); None = dropped
    dropped: dict[int, str]           # image index → reason
    # "marker:<id>:<k>": sticker corner k (OpenCV order), on the wall; "marker:<id>": the mean of
    # its four corners (the chord-plane centre, ~sagitta inside the wall), when all four resolved
    tie_points: dict[str, np.ndarray]
    tie_sigma: dict[str, np.ndarray]  # standard uncertainty per coordinate (mm)
    image_rms_px: dict[int, float]    # per-image reprojection RMS of the observations used
    rms_px: float
    n_observations: int
    excluded_refracted: int           # in-air observations whose line of sight crosses the cell
    warnings: tuple[str, ...]
    # per image: σ of the camera centre (x, y, z mm) and of the rotation (3 camera-frame angles, °)
    pose_sigma: dict[int, np.ndarray] = field(default_factory=dict)
    sigma0_px: float = float("nan")   # a-posteriori σ of one image coordinate (px)


def nominal_cell_crossing(cell: CellNominal, margin_mm: float = 3.0) -> CellCrossing:
    """``crosses(camera_centre, points)`` for the nominal cell: a vertical cylinder of the outer
    radius + ``margin_mm`` round ``cell.axis_xy_mm`` between the tube's ends (± margin).

    A point's line of sight crosses the cell when the segment from the camera passes inside the
    cylinder *before* reaching the point: for a point on the wall this is the far side (the
    segment's closest approach to the axis lies before the point); a sticker facing the camera
    has a clear line of sight however close it is to the limb.
    """
    r_test = cell.outer_radius_mm + margin_mm
    z_lo, z_hi = cell.z_range_mm[0] - margin_mm, cell.z_range_mm[1] + margin_mm
    axis = np.array(cell.axis_xy_mm, float)

    def crosses(centre: np.ndarray, points: np.ndarray) -> np.ndarray:
        centre = np.asarray(centre, float)
        d = np.asarray(points, float) - centre
        c = centre[:2] - axis
        dd = np.maximum(np.einsum("ij,ij->i", d[:, :2], d[:, :2]), 1e-12)   # vertical: inside or not
        cd = d[:, :2] @ c
        t_star = -cd / dd                      # closest approach to the axis
        disc = cd * cd - dd * (c @ c - r_test * r_test)
        sq = np.sqrt(np.maximum(disc, 0.0))
        lo, hi = np.maximum((-cd - sq) / dd, 0.0), np.minimum((-cd + sq) / dd, 1.0)
        z1, z2 = centre[2] + lo * d[:, 2], centre[2] + hi * d[:, 2]
        z_overlap = (np.maximum(z1, z2) >= z_lo) & (np.minimum(z1, z2) <= z_hi)
        return (disc > 0) & (t_star < 1.0) & (lo < hi) & z_overlap

    return crosses


# ---- small vectorised geometry ------------------------------------------------------------
def _exp_so3(w: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors → (n, 3, 3) rotation matrices (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def _project(camera: CameraModel, xc: np.ndarray, jacobian: bool):
    """Camera-frame points (N, 3) → pixels (N, 2) and d(pixel)/d(xc) (N, 2, 3)."""
    x, y, z = xc[:, 0], xc[:, 1], xc[:, 2]
    iz = 1.0 / z
    xn, yn = x * iz, y * iz
    xd, yd = camera.distort_normalized(xn, yn)
    uv = np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=1)
    if not jacobian:
        return uv, None
    k1, k2, k3, p1, p2 = camera.k1, camera.k2, camera.k3, camera.p1, camera.p2
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    j11 = radial + 2 * xn * xn * dradial + 2 * p1 * yn + 6 * p2 * xn
    j12 = 2 * xn * yn * dradial + 2 * p1 * xn + 2 * p2 * yn
    j22 = radial + 2 * yn * yn * dradial + 6 * p1 * yn + 2 * p2 * xn
    A = np.empty((len(z), 2, 3))
    A[:, 0, 0], A[:, 0, 1] = camera.fx * j11 * iz, camera.fx * j12 * iz
    A[:, 0, 2] = -camera.fx * (j11 * xn + j12 * yn) * iz
    A[:, 1, 0], A[:, 1, 1] = camera.fy * j12 * iz, camera.fy * j22 * iz
    A[:, 1, 2] = -camera.fy * (j12 * xn + j22 * yn) * iz
    return uv, A


def _robust(loss: str, s: np.ndarray):
    """ρ(s), ρ'(s) and ρ''(s) of a loss on s = |r|² / f²."""
    if loss == "linear":
        return s, np.ones_like(s), np.zeros_like(s)
    if loss == "soft_l1":
        q = np.sqrt(1.0 + s)
        return 2.0 * (q - 1.0), 1.0 / q, -0.5 / (q * q * q)
    if loss == "huber":
        big = s > 1.0
        rs = np.sqrt(np.where(big, s, 1.0))
        return (np.where(big, 2.0 * rs - 1.0, s), np.where(big, 1.0 / rs, 1.0),
                np.where(big, -0.5 / (rs * rs * rs), 0.0))
    return np.log1p(s), 1.0 / (1.0 + s), -1.0 / (1.0 + s) ** 2   # cauchy


def _segments(keys: np.ndarray, n: int):
    """Order sorting ``keys`` and the start of each key's run (for np.add.reduceat)."""
    order = np.argsort(keys, kind="stable")
    starts = np.searchsorted(keys[order], np.arange(n))
    return order, starts


def _sum_by(values: np.ndarray, order: np.ndarray | None, starts: np.ndarray, n: int) -> np.ndarray:
    """Sums of ``values`` per key (``order`` None: already sorted by key)."""
    if not len(values):
        return np.zeros((n,) + values.shape[1:])
    out = np.add.reduceat(values if order is None else values[order], starts.clip(max=len(values) - 1), axis=0)
    out[np.diff(np.append(starts, len(values))) == 0] = 0.0
    return out


def _triangulate(R, C, rays_img, rays_pt, xn, m):
    """Least-squares intersection of rays (the linear ray-distance form); (m, 3) points and
    the smallest eigenvalue of each point's mean (I − r rᵀ), a measure of the ray spread."""
    d = np.einsum("nji,nj->ni", R[rays_img], np.column_stack([xn, np.ones(len(xn))]))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    order, starts = _segments(rays_pt, m)
    A = _sum_by(P, order, starts, m)
    b = _sum_by(np.einsum("nij,nj->ni", P, C[rays_img]), order, starts, m)
    cnt = np.bincount(rays_pt, minlength=m).astype(float)
    spread = np.full(m, 0.0)
    ok = cnt >= 2
    spread[ok] = np.linalg.eigvalsh(A[ok] / cnt[ok, None, None])[:, 0]
    X = np.full((m, 3), np.nan)
    good = ok & (spread > 1e-4)
    X[good] = np.linalg.solve(A[good], b[good][:, :, None])[:, :, 0]
    return X, spread


# ---- the problem --------------------------------------------------------------------------
class _Problem:
    """Observations sorted by image and the parameters: poses and free (tie) points."""

    def __init__(self, camera, img, pt, uv, n_img, known, n_free):
        if np.any(np.diff(img) < 0):
            raise AssertionError("observations must be grouped by image")
        self.camera = camera
        self.img, self.pt, self.uv = img, pt, uv     # pt < 0: known point −pt − 1
        self.n_img, self.known, self.n_free = n_img, known, n_free
        self.free = pt >= 0
        self.fi, self.fp = img[self.free], pt[self.free]
        self.img_starts = np.searchsorted(img, np.arange(n_img))
        self.fimg_starts = np.searchsorted(self.fi, np.arange(n_img))
        self.pt_order, self.pt_starts = _segments(self.fp, n_free)
        self.Xo = np.empty((len(pt), 3))
        self.Xo[~self.free] = known[-pt[~self.free] - 1]

    def residuals(self, R, t, X, jacobian=False):
        self.Xo[self.free] = X[self.fp]
        Ri = R[self.img]
        a = np.einsum("nij,nj->ni", Ri, self.Xo)
        uv, A = _project(self.camera, a + t[self.img], jacobian)
        r = uv - self.uv
        if not jacobian:
            return r, None, None
        Jp = np.empty((len(r), 2, 6))
        # d/dω of exp([ω]×)·a = −[a]×, so each row of A maps to a × row
        Jp[:, :, 0] = a[:, None, 1] * A[:, :, 2] - a[:, None, 2] * A[:, :, 1]
        Jp[:, :, 1] = a[:, None, 2] * A[:, :, 0] - a[:, None, 0] * A[:, :, 2]
        Jp[:, :, 2] = a[:, None, 0] * A[:, :, 1] - a[:, None, 1] * A[:, :, 0]
        Jp[:, :, 3:] = A
        Jx = A[self.free] @ Ri[self.free]
        return r, Jp, Jx

    def normal_equations(self, r, Jp, Jx, w, Wm=None):
        """Blocks of JᵀWJ and the gradient Jᵀ(w ⊙ r): U (n,6,6), W per free observation (6,3),
        V (m,3,3), gp, gx. ``w`` (N, 2): gradient weights; ``Wm`` (N, 2, 2): the loss's Hessian
        in image coordinates (None: diag(w), plain reweighting)."""
        n, m, f = self.n_img, self.n_free, self.free
        HJp = Jp * w[:, :, None] if Wm is None else Wm @ Jp
        g = (w * r).reshape(-1)
        Jflat, HJflat = Jp.reshape(-1, 6), HJp.reshape(-1, 6)
        U, gp = np.zeros((n, 6, 6)), np.zeros((n, 6))
        ends = np.append(self.img_starts[1:], len(r))
        for i, (a, b) in enumerate(zip(2 * self.img_starts, 2 * ends)):
            U[i] = HJflat[a:b].T @ Jflat[a:b]
            gp[i] = Jflat[a:b].T @ g[a:b]
        HJx = Jx * w[f, :, None] if Wm is None else Wm[f] @ Jx
        JxT = Jx.transpose(0, 2, 1)
        Wb = Jp[f].transpose(0, 2, 1) @ HJx
        V = _sum_by(JxT @ HJx, self.pt_order, self.pt_starts, m)
        gx = _sum_by((JxT @ (w * r)[f][:, :, None])[:, :, 0], self.pt_order, self.pt_starts, m)
        return U, Wb, V, gp, gx

    def dense(self, blocks: np.ndarray) -> np.ndarray:
        """Per-observation (6, 3) blocks → the (6n, 3m) matrix they are blocks of."""
        D = np.zeros((self.n_img, 6, self.n_free, 3))
        D[self.fi, :, self.fp, :] = blocks
        return D.reshape(6 * self.n_img, 3 * self.n_free)

    def schur(self, U, Wb, Vinv):
        """S = U − W V⁻¹ Wᵀ (6n × 6n): V⁻¹ = M Mᵀ per point, so S = U − G Gᵀ with G = W M."""
        n = self.n_img
        M = np.linalg.cholesky(Vinv)
        G = self.dense(Wb @ M[self.fp])
        S = -(G @ G.T)
        S.reshape(n, 6, n, 6)[np.arange(n), :, np.arange(n), :] += U
        return S


def _solve(prob: _Problem, R, t, X, loss, f_scale, q=None, max_iter=40, tol_mm=1e-4,
           loss_hessian=False):
    """Robust Levenberg–Marquardt with the points Schur-eliminated; ``q`` (N, 2) relative weights
    (1/variance, ~1) of the image coordinates, the loss acting on the weighted residuals.
    Stops when no point or camera moves by more than ``tol_mm`` (rotations: tol_mm per metre).
    ``loss_hessian``: use the loss's own curvature (Newton on the loss; converges in a few steps
    near the optimum, overshoots far from it) instead of plain reweighting."""
    n, m = prob.n_img, prob.n_free
    fi, fp = prob.fi, prob.fp
    q = np.ones((len(prob.img), 2)) if q is None else q

    def cost_of(r):
        """Cost, gradient weights (N, 2) and (``loss_hessian``) the loss's Hessian (N, 2, 2) in
        image coordinates: along the weighted residual ρ' + 2 s ρ'' (≥ 0), across it ρ'."""
        rq = np.sqrt(q) * r
        s = np.einsum("ij,ij->i", rq, rq) / f_scale ** 2
        rho, d1, d2 = _robust(loss, s)
        along = np.maximum(d1 + 2.0 * s * d2, 0.0)
        u = rq / np.maximum(np.linalg.norm(rq, axis=1, keepdims=True), 1e-300)
        H = d1[:, None, None] * np.eye(2) + (along - d1)[:, None, None] * u[:, :, None] * u[:, None, :]
        sq = np.sqrt(q)
        Wm = H * sq[:, :, None] * sq[:, None, :] if loss_hessian else None
        return 0.5 * f_scale ** 2 * rho.sum(), q * d1[:, None], Wm

    r, Jp, Jx = prob.residuals(R, t, X, jacobian=True)
    cost, w, Wm = cost_of(r)
    lam = 1e-4
    for _ in range(max_iter):
        U, Wb, V, gp, gx = prob.normal_equations(r, Jp, Jx, w, Wm)
        dU, dV = np.einsum("nii->ni", U), np.einsum("nii->ni", V)
        improved = False
        for _ in range(10):
            Ud = U + (lam * dU + 1e-12)[:, :, None] * np.eye(6)
            Vinv = np.linalg.inv(V + (lam * dV + 1e-12)[:, :, None] * np.eye(3))
            S = prob.schur(Ud, Wb, Vinv)
            vg = np.einsum("nij,nj->ni", Vinv, gx)
            rhs = gp - _sum_by(np.einsum("nij,nj->ni", Wb, vg[fp]), None, prob.fimg_starts, n)
            dp = np.linalg.solve(S, -rhs.reshape(-1)).reshape(n, 6)
            back = _sum_by(np.einsum("nji,nj->ni", Wb, dp[fi]), prob.pt_order, prob.pt_starts, m)
            dx = -np.einsum("nij,nj->ni", Vinv, gx + back)
            R_new = _exp_so3(dp[:, :3]) @ R
            t_new, X_new = t + dp[:, 3:], X + dx
            r_new, Jp_new, Jx_new = prob.residuals(R_new, t_new, X_new, jacobian=True)
            cost_new, w_new, Wm_new = cost_of(r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        R, t, X, r, Jp, Jx, cost, w, Wm = R_new, t_new, X_new, r_new, Jp_new, Jx_new, cost_new, w_new, Wm_new
        lam = max(lam / 10.0, 1e-9)
        small = (np.abs(dp[:, :3]).max(initial=0.0) < 1e-3 * tol_mm
                 and np.abs(dp[:, 3:]).max(initial=0.0) < tol_mm and np.abs(dx).max(initial=0.0) < tol_mm)
        if rel < 1e-12 or small:
            break
    return R, t, X, r, Jp, Jx, w


# ---- initialisation -----------------------------------------------------------------------
def _pnp(camera: CameraModel, obj, uv, threshold_px):
    """Pose from 3D–2D correspondences: SQPnP + LM on all of them if every residual is below
    ``threshold_px``, else SQPnP inside RANSAC and LM on the inliers. None if it fails."""
    obj = np.ascontiguousarray(obj, np.float64)
    uv = np.ascontiguousarray(uv, np.float64)
    K, dist = camera.K, camera.dist

    def refined(rvec, tvec, sel):
        rvec, tvec = cv2.solvePnPRefineLM(obj[sel], uv[sel], K, dist, rvec, tvec)
        pose = Pose(R=cv2.Rodrigues(rvec)[0], t=tvec.ravel())
        if np.any((obj @ pose.R.T + pose.t)[:, 2] <= 0):
            return None, np.inf
        return pose, np.linalg.norm(pose.project(camera, obj[sel]) - uv[sel], axis=1).max()

    ok, rvec, tvec = cv2.solvePnP(obj, uv, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if ok:
        pose, worst = refined(rvec, tvec, slice(None))
        if worst < threshold_px:
            return pose
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, uv, K, dist, iterationsCount=200,
                                             reprojectionError=threshold_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    return refined(rvec, tvec, inl.ravel())[0]


def adjust(camera: CameraModel, detections: list[ImageDetections], layout: TargetLayout,
           cell: CellNominal, cell_surface: CellCrossing | None = None, loss: str = "soft_l1",
           f_scale_px: float | None = None, min_control_markers: int = 4, max_image_rms_px: float = 2.0,
           outlier_sigma: float = 6.0, margin_mm: float = 3.0,
           per_marker_variance: bool = True) -> BundleResult:
    """Orient every image and measure the cell stickers' corners against the control targets.

    ``detections[i]`` is image i (poses, ``dropped`` and the per-image dicts are keyed by that
    position). ``loss`` is one of ``LOSSES``, bending at ``f_scale_px`` (None: 0.5 px for the
    first round, then twice the robust σ of the residuals). ``cell_surface(centre, points) → mask`` replaces the nominal-cylinder line-of-sight
    test (``nominal_cell_crossing``). An image with fewer than ``min_control_markers`` control
    markers is oriented by resection on the tie points, or dropped with a reason. Observations
    farther than ``outlier_sigma`` σ (and 1 px) from their projection are rejected; an image whose
    RMS stays above ``max_image_rms_px`` is dropped as diverged.
    """
    if loss not in LOSSES:
        raise ValueError(f"loss = {loss!r}: expected one of {', '.join(LOSSES)}")
    if len(detections) < 2:
        raise ValueError(f"{len(detections)} image(s): bundle adjustment needs at least 2")
    for i, det in enumerate(detections):
        if (det.width, det.height) != (camera.width, camera.height):
            raise ValueError(f"image {i}: {det.width}×{det.height} px but the camera model is for "
                             f"{camera.width}×{camera.height} px: use a camera file for this size "
                             "(CameraModel.scaled)")
    control = layout.control_markers()
    if not control:
        raise ValueError("the target layout has no control markers: the frame cannot be fixed")
    crosses = cell_surface or nominal_cell_crossing(cell, margin_mm)
    cell_ids = set(layout.cell.ids)
    n = len(detections)
    warnings: list[str] = []

    # ---- gather in-air corner observations (4 consecutive rows per marker, grouped by image) ----
    ctrl_ids = np.array(sorted(control))
    sticker_ids = np.array(sorted(cell_ids), int)
    known = np.concatenate([control[i]["corners"] for i in ctrl_ids])      # (4·K, 3)
    top = int(max(ctrl_ids.max(), sticker_ids.max(initial=0))) + 1
    ctrl_slot, tie_slot = np.full(top, -1), np.full(top, -1)
    ctrl_slot[ctrl_ids] = np.arange(len(ctrl_ids))
    tie_slot[sticker_ids] = np.arange(len(sticker_ids))
    k4 = np.arange(4)
    img_l, pt_l, uv_l = [], [], []
    for i, det in enumerate(detections):
        ids = np.asarray(det.marker_ids, int).ravel()
        corners = np.asarray(det.marker_corners, float).reshape(-1, 4, 2)
        ok = (ids >= 0) & (ids < top)
        ok[ok] = (ctrl_slot[ids[ok]] >= 0) | (tie_slot[ids[ok]] >= 0)
        uniq, counts = np.unique(ids[ok], return_counts=True)
        if (counts > 1).any():
            dup = uniq[counts > 1]
            warnings.append(f"duplicates: image {i} shows marker(s) {dup.tolist()} more than once: "
                            "ignored there")
            ok &= ~np.isin(ids, dup)
        ids, corners = ids[ok], corners[ok]
        c = ctrl_slot[ids]
        pts = np.where((c >= 0)[:, None], -(4 * c[:, None] + k4) - 1, 4 * tie_slot[ids][:, None] + k4)
        img_l.append(np.full(pts.size, i))
        pt_l.append(pts.ravel())
        uv_l.append(corners.reshape(-1, 2))
    img, pt, uv = np.concatenate(img_l), np.concatenate(pt_l), np.concatenate(uv_l)
    if not len(pt):
        raise ValueError("no control or cell-sticker markers in any image: check the layout's "
                         "dictionary and ids against the photos")
    tie_keys = [(int(sticker_ids[j // 4]), j % 4) for j in range(4 * len(sticker_ids))]
    m_all = len(tie_keys)
    is_ctrl = pt < 0
    xyz = np.zeros((len(pt), 3))            # each observation's 3D point (tie: current guess)
    xyz[is_ctrl] = known[-pt[is_ctrl] - 1]
    xn, yn = camera.pixel_to_normalized(uv[:, 0], uv[:, 1])
    norm_xy = np.column_stack([xn, yn])

    threshold = 2.0 + 1e-3 * np.hypot(camera.width, camera.height)   # RANSAC, px
    poses: list[Pose | None] = [None] * n
    dropped: dict[int, str] = {}
    refracted = np.zeros(len(pt), bool)

    bounds = np.searchsorted(img, np.arange(n + 1))     # observations are grouped by image

    def mark_refracted(i, which):
        s = slice(bounds[i], bounds[i + 1])
        rows = which[s] & np.isfinite(xyz[s]).all(axis=1)
        refracted[s][rows] = crosses(poses[i].centre, xyz[s][rows])
        quad = refracted[s].reshape(-1, 4)      # a marker is detected as a whole: any corner
        quad[:] = quad.any(axis=1, keepdims=True)

    # ---- per-image poses from the control markers (RANSAC first: refracted ones are outliers) ----
    for i in range(n):
        sel = np.zeros(len(pt), bool)
        sel[bounds[i]:bounds[i + 1]] = is_ctrl[bounds[i]:bounds[i + 1]]
        if sel.sum() // 4 < min_control_markers:
            continue
        pose = _pnp(camera, xyz[sel], uv[sel], threshold)
        if pose is None:
            continue
        poses[i] = pose
        mark_refracted(i, is_ctrl)
        clear = sel & ~refracted
        if clear.sum() < sel.sum() and clear.sum() // 4 >= min_control_markers:
            poses[i] = _pnp(camera, xyz[clear], uv[clear], threshold) or pose
            mark_refracted(i, is_ctrl)
    if not any(p is not None for p in poses):
        raise ValueError(f"no image sees ≥ {min_control_markers} control markers (ids "
                         f"{min(control)}–{max(control)}): the frame cannot be fixed; check that "
                         "the control posts are in view and in the target layout")

    def triangulate():
        oriented = np.array([p is not None for p in poses])
        sel = ~is_ctrl & oriented[img] & ~refracted
        Rs = np.stack([p.R if p is not None else np.eye(3) for p in poses])
        Cs = np.stack([p.centre if p is not None else np.zeros(3) for p in poses])
        X, _ = _triangulate(Rs, Cs, img[sel], pt[sel], norm_xy[sel], m_all)
        xyz[~is_ctrl] = X[pt[~is_ctrl]]
        return X

    def tie_lines_of_sight():
        for i in range(n):
            if poses[i] is not None:
                mark_refracted(i, ~is_ctrl)

    # ---- tie points: a first guess where each ray meets the nominal wall (robust to far-side
    # views), the line-of-sight test, then triangulation; then resection of images without control
    X0 = np.zeros((0, 3))
    if m_all:
        oriented = np.array([p is not None for p in poses])
        sel = ~is_ctrl & oriented[img]
        xyz[~is_ctrl] = np.nan
        xyz[~is_ctrl] = _wall_guess(poses, img[sel], pt[sel], norm_xy[sel], cell, m_all)[pt[~is_ctrl]]
        tie_lines_of_sight()
        for _ in range(2):
            X0 = triangulate()
            tie_lines_of_sight()
        X0 = triangulate()
    for i in range(n):
        if poses[i] is not None:
            continue
        n_ctrl = ((img == i) & is_ctrl).sum() // 4
        sel = (img == i) & np.isfinite(xyz).all(axis=1)
        n_tie = (sel & ~is_ctrl).sum() // 4
        if n_tie < min_control_markers:
            why = (f"too few control points: {n_ctrl} control marker(s) (need {min_control_markers})"
                   if n_ctrl < min_control_markers else
                   f"its {n_ctrl} control markers fit no single pose (PnP + RANSAC failed)")
            dropped[i] = f"{why}, and {n_tie} triangulated cell sticker(s) for resection"
            continue
        pose = _pnp(camera, xyz[sel], uv[sel], threshold)
        if pose is None:
            dropped[i] = "resection on the cell stickers failed (RANSAC found no consistent pose)"
            continue
        poses[i] = pose
        mark_refracted(i, np.ones(len(pt), bool))
        warnings.append(f"resected: image {i} sees {n_ctrl} control marker(s); oriented on "
                        f"{n_tie} cell stickers")
    if m_all:
        X0 = triangulate()
        tie_lines_of_sight()

    # ---- adjust; reject outliers and diverged images; repeat ----
    use = ~refracted
    n_outliers = 0
    high_rms = ""
    f_scale = 0.5 if f_scale_px is None else f_scale_px
    max_rounds = 5
    for round_ in range(max_rounds):
        oriented = np.array([p is not None for p in poses])
        use &= oriented[img] & np.isfinite(xyz).all(axis=1)
        if m_all:   # a tie point needs two images
            n_views = np.bincount(pt[use & ~is_ctrl], minlength=m_all)
            use &= is_ctrl | (n_views[pt.clip(0)] >= 2)
        per_img = np.bincount(img[use], minlength=n)
        for i in np.flatnonzero(oriented & (per_img < 8)):
            dropped[int(i)] = f"too few usable in-air observations ({per_img[i]}) after exclusions"
            poses[i] = None
        oriented = np.array([p is not None for p in poses])
        use &= oriented[img]
        if oriented.sum() < 2:
            raise ValueError(f"only {oriented.sum()} image(s) could be oriented, need ≥ 2; "
                             f"dropped: {dropped}")
        imgs = np.flatnonzero(oriented)
        img_map = -np.ones(n, int)
        img_map[imgs] = np.arange(len(imgs))
        tie_used = np.unique(pt[use & ~is_ctrl])
        pt_map = -np.ones(max(m_all, 1), int)
        pt_map[tie_used] = np.arange(len(tie_used))
        p_pt = np.where(is_ctrl[use], pt[use], pt_map[pt[use].clip(0)])
        prob = _Problem(camera, img_map[img[use]], p_pt, uv[use], len(imgs), known, len(tie_used))
        R = np.stack([poses[i].R for i in imgs])
        t = np.stack([poses[i].t for i in imgs])
        # rounds that only find outliers need not converge as tightly as the last one
        R, t, X, r, Jp, Jx, w = _solve(prob, R, t, X0[tie_used], loss, f_scale, max_iter=4,
                                       tol_mm=1e-3)
        for k, i in enumerate(imgs):
            poses[i] = Pose(R=R[k], t=t[k])
        X0[tie_used] = X
        e = np.linalg.norm(r, axis=1)
        sigma_robust = np.median(e) / np.sqrt(2 * np.log(2.0))    # Rayleigh median → σ
        if f_scale_px is None:
            # detection errors are heavy-tailed: the loss bends at 2 σ of the inliers
            f_scale = max(2.0 * sigma_robust, 0.02)
        bad = e > max(outlier_sigma * sigma_robust, 1.0)
        # judge each image on its inliers: a few gross outliers are rejected, not the image
        cnt = np.bincount(prob.img, minlength=len(imgs))
        n_bad = np.bincount(prob.img, bad, len(imgs))
        good_sq = np.bincount(prob.img, np.where(bad, 0.0, e * e), len(imgs))
        img_rms = np.sqrt(good_sq / np.maximum(cnt - n_bad, 1))
        diverged = (img_rms > max_image_rms_px) | (n_bad > 0.5 * cnt)
        if diverged.sum() > 0.5 * len(imgs):
            # most images at once is not one bad image but a bad model: report it, drop none
            high_rms = (f"high_rms: {int(diverged.sum())} of {len(imgs)} images have a reprojection "
                        f"RMS above {max_image_rms_px} px (median {np.median(img_rms):.2f} px): check "
                        "the camera file against these photos, the target layout and the cell")
            diverged[:] = False
        if not bad.any() and not diverged.any():
            break
        if round_ == max_rounds - 1:
            warnings.append(f"bundle: outlier rejection did not settle in {max_rounds} rounds")
            break
        for k in np.flatnonzero(diverged):
            dropped[int(imgs[k])] = (f"diverged: reprojection RMS {img_rms[k]:.2f} px over "
                                     f"{cnt[k] - n_bad[k]} inliers, {n_bad[k]} of {cnt[k]} "
                                     f"observations are outliers (limit {max_image_rms_px} px)")
            poses[imgs[k]] = None
        n_outliers += int(bad.sum())
        use[np.flatnonzero(use)[bad]] = False
    if high_rms:
        warnings.append(high_rms)
    if n_outliers:
        warnings.append(f"outliers: {n_outliers} in-air observation(s) rejected "
                        f"(> {outlier_sigma} σ and > 1 px)")
    # detection noise differs between markers (size, background, foreshortening): estimate a
    # variance per marker from its own residuals and weight by it, so that the covariance
    # describes each tie point by the scatter of its own observations
    tie_of = tie_used[prob.pt.clip(0)] if len(tie_used) else np.zeros(len(prob.pt), int)
    marker = np.where(prob.pt < 0, (-prob.pt - 1) // 4, len(ctrl_ids) + tie_of // 4)
    n_params = 3.0 * np.bincount(len(ctrl_ids) + tie_used // 4, minlength=len(ctrl_ids) + len(sticker_ids))
    q = _marker_weights(r, w, marker, n_params) if per_marker_variance else None
    R, t, X, r, Jp, Jx, w = _solve(prob, R, t, X, loss, f_scale, q=q, loss_hessian=True)
    for k, i in enumerate(imgs):
        poses[i] = Pose(R=R[k], t=t[k])
    sigma_sq, pose_sigma, tie_points, tie_sigma = _covariance(
        prob, R, t, X, r, Jp, Jx, w, imgs, [tie_keys[j] for j in tie_used], q)
    seen = {tie_keys[j][0] for j in np.unique(pt[~is_ctrl])}
    unresolved = sorted(seen - {tie_keys[j][0] for j in tie_used})
    if unresolved:
        warnings.append(f"unresolved_stickers: {len(unresolved)} cell sticker(s) seen clear of the "
                        f"cell in fewer than 2 oriented images: {unresolved[:20]}"
                        + (" …" if len(unresolved) > 20 else ""))
    e2 = np.einsum("ij,ij->i", r, r)
    cnt = np.bincount(prob.img, minlength=len(imgs))
    img_rms = np.sqrt(np.bincount(prob.img, e2, len(imgs)) / np.maximum(cnt, 1))
    return BundleResult(
        poses=poses, dropped=dict(sorted(dropped.items())), tie_points=tie_points,
        tie_sigma=tie_sigma, image_rms_px={int(i): float(img_rms[k]) for k, i in enumerate(imgs)},
        rms_px=float(np.sqrt(e2.mean())), n_observations=int(len(r)),
        excluded_refracted=int((refracted & oriented[img]).sum()), warnings=tuple(warnings),
        pose_sigma=pose_sigma, sigma0_px=float(np.sqrt(sigma_sq)))


def _marker_weights(r, w, marker, n_params, prior_dof: float = 8.0) -> np.ndarray:
    """Relative weights σ²/σ_marker,k² (N, 2) from each marker's robustly weighted residuals in
    each image coordinate k (detection noise is often anisotropic: u ≠ v); a marker's redundancy
    per coordinate is its observation count less half its ``n_params`` (3 per tie point); its
    variances are shrunk towards the common one with ``prior_dof`` degrees of freedom."""
    n_g = len(n_params)
    red = np.maximum(np.bincount(marker, minlength=n_g) - 0.5 * n_params, 0.0)
    e2 = w * r * r
    s_ref = e2.sum() / max(2.0 * red.sum(), 1.0)
    q = np.empty_like(r)
    for k in range(2):
        s_k = e2[:, k].sum() / max(red.sum(), 1.0)
        var = (np.bincount(marker, e2[:, k], n_g) + prior_dof * s_k) / (red + prior_dof)
        q[:, k] = s_ref / var[marker]
    return q


def _wall_guess(poses, rays_img, rays_pt, norm_xy, cell: CellNominal, m):
    """Per tie point, the median of where its rays first meet the nominal outer wall: a far-side
    view (through the cell) lands on the near wall, far from the others, and the median ignores it."""
    Rs = np.stack([p.R if p is not None else np.eye(3) for p in poses])
    Cs = np.stack([p.centre if p is not None else np.zeros(3) for p in poses])
    d = np.einsum("nji,nj->ni", Rs[rays_img], np.column_stack([norm_xy, np.ones(len(norm_xy))]))
    o = Cs[rays_img] - np.array([*cell.axis_xy_mm, 0.0])
    a = np.einsum("ij,ij->i", d[:, :2], d[:, :2])
    b = np.einsum("ij,ij->i", o[:, :2], d[:, :2])
    c = np.einsum("ij,ij->i", o[:, :2], o[:, :2]) - cell.outer_radius_mm ** 2
    disc = b * b - a * c
    s = (-b - np.sqrt(np.where(disc > 0, disc, np.nan))) / a
    hit = Cs[rays_img] + s[:, None] * d
    ok = np.isfinite(s)
    hit, pts = hit[ok], rays_pt[ok]
    out = np.full((m, 3), np.nan)
    cnt = np.bincount(pts, minlength=m)
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    has = cnt > 0
    for k in range(3):     # per-point (lower) median of each coordinate
        order = np.lexsort((hit[:, k], pts))
        out[has, k] = hit[order, k][(starts + (cnt - 1) // 2)[has]]
    return out


def _covariance(prob: _Problem, R, t, X, r, Jp, Jx, w, imgs, keys, q=None):
    """σ₀², pose σ (centre mm, rotation °) and tie points with σ, from (JᵀWJ)⁻¹ σ₀² with the
    points Schur-eliminated: Cov(X_k, X_l) = δ_kl V_k⁻¹ + H_kᵀ S⁻¹ H_l, H = W V⁻¹. ``q``: the
    observations' relative weights (variances), ``w``: those times the loss's weights."""
    U, Wb, V, _, _ = prob.normal_equations(r, Jp, Jx, w)
    n, m = prob.n_img, prob.n_free
    dof = 2 * len(r) - 6 * n - 3 * m
    # σ₀² of the robustly weighted residuals, divided by the loss's mean weight (Huber's
    # correction): the down-weighted tails would otherwise understate it
    q = np.ones_like(r) if q is None else q
    sigma_sq = float(np.sum(w * r * r) / max(dof, 1) / np.mean(w / q))
    Vinv = np.linalg.inv(V) if m else np.zeros((0, 3, 3))
    S = prob.schur(U, Wb, Vinv)
    L = cholesky(S, lower=True)
    Sinv = cho_solve((L, True), np.eye(len(S)))
    pose_sigma: dict[int, np.ndarray] = {}
    for k, i in enumerate(imgs):
        cov = sigma_sq * Sinv[6 * k:6 * k + 6, 6 * k:6 * k + 6]
        tx = np.array([[0, -t[k, 2], t[k, 1]], [t[k, 2], 0, -t[k, 0]], [-t[k, 1], t[k, 0], 0]])
        Jc = np.hstack([-R[k].T @ tx, -R[k].T])        # d(centre)/d(ω, t)
        pose_sigma[int(i)] = np.concatenate([np.sqrt(np.diag(Jc @ cov @ Jc.T)),
                                             np.rad2deg(np.sqrt(np.diag(cov)[:3]))])
    tie_points: dict[str, np.ndarray] = {}
    tie_sigma: dict[str, np.ndarray] = {}
    if not m:
        return sigma_sq, pose_sigma, tie_points, tie_sigma
    Hm = prob.dense(Wb @ Vinv[prob.fp]).reshape(6 * n, m, 3)
    # a sticker's centre: the mean of its four corners (a chord-plane point, ~sagitta inside
    # the wall), its σ with the corners' correlations
    by_marker: dict[int, list[int]] = {}
    for q, (mid, _k) in enumerate(keys):
        by_marker.setdefault(mid, []).append(q)
    full = [mid for mid, qs in by_marker.items() if len(qs) == 4]
    Hc = (np.stack([Hm[:, by_marker[mid], :].sum(axis=1) for mid in full], axis=1) if full
          else np.zeros((6 * n, 0, 3)))
    Hall = np.concatenate([Hm, Hc], axis=1)
    # Hᵀ S⁻¹ H by blocks: with S = L Lᵀ, Z = L⁻¹ H and the blocks are ZᵀZ (one triangular solve)
    Z = solve_triangular(L, Hall.reshape(6 * n, -1), lower=True).reshape(Hall.shape)
    extra = np.einsum("pja,pjb->jab", Z, Z)
    cov_pts = sigma_sq * (Vinv + extra[:m])
    for q, (mid, k) in enumerate(keys):
        tie_points[f"marker:{mid}:{k}"] = X[q].copy()
        tie_sigma[f"marker:{mid}:{k}"] = np.sqrt(np.diag(cov_pts[q]))
    for c, mid in enumerate(full):
        qs = by_marker[mid]
        cov_c = sigma_sq * (Vinv[qs].sum(axis=0) + extra[m + c]) / 16.0
        tie_points[f"marker:{mid}"] = X[qs].mean(axis=0)
        tie_sigma[f"marker:{mid}"] = np.sqrt(np.diag(cov_c))
    return sigma_sq, pose_sigma, tie_points, tie_sigma
