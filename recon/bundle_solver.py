"""The bundle adjustment's solver: sparse Levenberg–Marquardt with the points Schur-eliminated.

Levenberg–Marquardt on the reprojection error with a robust loss applied by iteratively
reweighted normal equations, analytic Jacobians (pose 6 + point 3 per observation) and the
points eliminated by the Schur complement, so each step solves a 6n × 6n system (n images).
Each marker can get its own variance per image coordinate from its residuals
(``marker_weights``: detection noise differs between markers and between u and v). The
covariance is (JᵀWJ)⁻¹ σ₀² from the same Schur structure. Units: mm, px; rotations in the
camera frame: ``R ← exp([ω]×) R``.

Speed: the per-observation loops (projection with Jacobians, the normal equations' blocks, the
reduced camera system) are compiled (``recon.bundle_kernels``); the dense parts are 6n × 6n. On
a loaded machine multi-threaded BLAS spin-waits (5× slower here): run with
OPENBLAS_NUM_THREADS=1 where the cores are already busy (e.g. beside a detection pool).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular

from recon.bundle_kernels import normal_blocks, project_observations, reduced_camera_system

LOSSES = ("linear", "soft_l1", "huber", "cauchy")


# ---- small vectorised geometry ------------------------------------------------------------
def exp_so3(w: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors → (n, 3, 3) rotation matrices (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def robust_loss(loss: str, s: np.ndarray):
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


def segments(keys: np.ndarray, n: int):
    """Order sorting ``keys`` and the start of each key's run (for np.add.reduceat)."""
    order = np.argsort(keys, kind="stable")
    starts = np.searchsorted(keys[order], np.arange(n))
    return order, starts


def sum_by(values: np.ndarray, order: np.ndarray | None, starts: np.ndarray, n: int) -> np.ndarray:
    """Sums of ``values`` per key (``order`` None: already sorted by key)."""
    if not len(values):
        return np.zeros((n,) + values.shape[1:])
    out = np.add.reduceat(values if order is None else values[order], starts.clip(max=len(values) - 1), axis=0)
    out[np.diff(np.append(starts, len(values))) == 0] = 0.0
    return out


# ---- the problem --------------------------------------------------------------------------
class BundleProblem:
    """Observations sorted by image and the parameters: poses and free (tie) points."""

    def __init__(self, camera, img, pt, uv, n_img, known, n_free):
        if np.any(np.diff(img) < 0):
            raise AssertionError("observations must be grouped by image")
        self.camera = camera
        self.img = np.ascontiguousarray(img, np.int64)
        self.pt = pt                                  # pt < 0: known point −pt − 1
        self.uv = np.ascontiguousarray(uv, float)
        self.n_img, self.known, self.n_free = n_img, known, n_free
        self.free = pt >= 0
        self.fi = self.img[self.free]
        self.fp = np.ascontiguousarray(pt[self.free], np.int64)
        self.img_starts = np.searchsorted(img, np.arange(n_img))
        self.fimg_starts = np.searchsorted(self.fi, np.arange(n_img))
        self.pt_order, self.pt_starts = segments(self.fp, n_free)
        self.Xo = np.empty((len(pt), 3))
        self.Xo[~self.free] = known[-pt[~self.free] - 1]
        self.free_obs = np.flatnonzero(self.free)
        self.free_pos = np.full(len(pt), -1, np.int64)
        self.free_pos[self.free_obs] = np.arange(len(self.free_obs))
        c = camera
        self.cam = np.array([c.fx, c.fy, c.cx, c.cy, c.k1, c.k2, c.k3, c.p1, c.p2], float)

    def residuals(self, R, t, X, jacobian=False):
        """Residuals (N, 2) px and, with ``jacobian``, d/d(pose) (N, 2, 6) and d/d(free point)
        (Nf, 2, 3) (``bundle_kernels.project_observations``)."""
        self.Xo[self.free] = X[self.fp]
        r, Jp, Jx = project_observations(np.ascontiguousarray(R, float), np.ascontiguousarray(t, float),
                                         self.Xo, self.img, self.uv, self.cam, self.free_pos,
                                         len(self.fp), jacobian)
        return (r, Jp, Jx) if jacobian else (r, None, None)

    def normal_equations(self, r, Jp, Jx, w, Wm=None):
        """Blocks of JᵀWJ and the gradient Jᵀ(w ⊙ r): U (n,6,6), W per free observation (6,3),
        V (m,3,3), gp, gx. ``w`` (N, 2): gradient weights; ``Wm`` (N, 2, 2): the loss's Hessian
        in image coordinates (None: diag(w), plain reweighting)."""
        use_wm = Wm is not None
        return normal_blocks(r, Jp, Jx, np.ascontiguousarray(w, float),
                             Wm if use_wm else np.zeros((1, 2, 2)), use_wm, self.img,
                             self.free_obs, self.fp, self.n_img, self.n_free)

    def dense(self, blocks: np.ndarray) -> np.ndarray:
        """Per-observation (6, 3) blocks → the (6n, 3m) matrix they are blocks of."""
        D = np.zeros((self.n_img, 6, self.n_free, 3))
        D[self.fi, :, self.fp, :] = blocks
        return D.reshape(6 * self.n_img, 3 * self.n_free)

    def schur(self, U, Wb, Vinv):
        """S = U − W V⁻¹ Wᵀ (6n × 6n), over the pairs of each tie point's observations
        (``bundle_kernels.reduced_camera_system``)."""
        return reduced_camera_system(U, Wb, np.ascontiguousarray(Vinv), self.fi, self.fp,
                                     self.pt_order, self.pt_starts)


def solve(prob: BundleProblem, R, t, X, loss, f_scale, q=None, max_iter=40, tol_mm=1e-4,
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
        rho, d1, d2 = robust_loss(loss, s)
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
            rhs = gp - sum_by(np.einsum("nij,nj->ni", Wb, vg[fp]), None, prob.fimg_starts, n)
            dp = np.linalg.solve(S, -rhs.reshape(-1)).reshape(n, 6)
            back = sum_by(np.einsum("nji,nj->ni", Wb, dp[fi]), prob.pt_order, prob.pt_starts, m)
            dx = -np.einsum("nij,nj->ni", Vinv, gx + back)
            R_new = exp_so3(dp[:, :3]) @ R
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


def marker_weights(r, w, marker, n_params, prior_dof: float = 8.0) -> np.ndarray:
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


def covariance(prob: BundleProblem, R, t, X, r, Jp, Jx, w, imgs, keys, q=None):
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
