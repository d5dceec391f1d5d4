"""The bundle adjustment's per-observation loops, compiled (numba).

Each Levenberg–Marquardt step of ``recon.bundle_solver`` projects every in-air observation with
its Jacobian, sums the normal equations' blocks per image and per tie point, and forms the
reduced camera system S = U − W V⁻¹ Wᵀ. As array code these were ~40 numpy calls on (N, 2, 6)
and (N, 2, 3) stacks of tiny matrices, and S a dense (6n × 3m) product although each tie
point is seen in a few of the n images. Here each is one pass over the observations (S: over
the pairs of observations of each tie point), the same arithmetic as the array code
(``tests/test_bundle_kernels.py`` compares them with it). Units: mm, px.

``cache=True``: compiled once per machine into __pycache__.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def project_observations(R, t, Xo, img, uv, cam, free_pos, n_free_obs, jacobian):
    """Residuals (N, 2) px of observations of points ``Xo`` (N, 3) world mm in images ``img``
    (poses R (n, 3, 3), t (n, 3): x_cam = R X + t), against ``uv`` (N, 2); with ``jacobian``
    also d(r)/d(ω, t) (N, 2, 6) (rotation as R ← exp([ω]×) R) and d(r)/d(X) (n_free_obs, 2, 3)
    at the rows ``free_pos`` (N,) names (−1: a known point). ``cam``: fx, fy, cx, cy, k1, k2,
    k3, p1, p2."""
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = (cam[0], cam[1], cam[2], cam[3], cam[4], cam[5],
                                          cam[6], cam[7], cam[8])
    N = Xo.shape[0]
    r = np.empty((N, 2))
    Jp = np.empty((N if jacobian else 0, 2, 6))
    Jx = np.empty((n_free_obs if jacobian else 0, 2, 3))
    for o in range(N):
        i = img[o]
        a0 = R[i, 0, 0] * Xo[o, 0] + R[i, 0, 1] * Xo[o, 1] + R[i, 0, 2] * Xo[o, 2]
        a1 = R[i, 1, 0] * Xo[o, 0] + R[i, 1, 1] * Xo[o, 1] + R[i, 1, 2] * Xo[o, 2]
        a2 = R[i, 2, 0] * Xo[o, 0] + R[i, 2, 1] * Xo[o, 1] + R[i, 2, 2] * Xo[o, 2]
        x, y, z = a0 + t[i, 0], a1 + t[i, 1], a2 + t[i, 2]
        iz = 1.0 / z
        xn, yn = x * iz, y * iz
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        r[o, 0] = fx * xd + cx - uv[o, 0]
        r[o, 1] = fy * yd + cy - uv[o, 1]
        if not jacobian:
            continue
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        j11 = radial + 2 * xn * xn * dradial + 2 * p1 * yn + 6 * p2 * xn
        j12 = 2 * xn * yn * dradial + 2 * p1 * xn + 2 * p2 * yn
        j22 = radial + 2 * yn * yn * dradial + 6 * p1 * yn + 2 * p2 * xn
        A00, A01 = fx * j11 * iz, fx * j12 * iz
        A02 = -fx * (j11 * xn + j12 * yn) * iz
        A10, A11 = fy * j12 * iz, fy * j22 * iz
        A12 = -fy * (j12 * xn + j22 * yn) * iz
        for k, (b0, b1, b2) in enumerate(((A00, A01, A02), (A10, A11, A12))):
            # d/dω of exp([ω]×)·a = −[a]×: each row of A maps to a × row
            Jp[o, k, 0] = a1 * b2 - a2 * b1
            Jp[o, k, 1] = a2 * b0 - a0 * b2
            Jp[o, k, 2] = a0 * b1 - a1 * b0
            Jp[o, k, 3], Jp[o, k, 4], Jp[o, k, 5] = b0, b1, b2
            f = free_pos[o]
            if f >= 0:
                for c in range(3):
                    Jx[f, k, c] = b0 * R[i, 0, c] + b1 * R[i, 1, c] + b2 * R[i, 2, c]
    return r, Jp, Jx


@njit(cache=True, error_model="numpy")
def _weigh(J, row, o, w, Wm, use_wm, out):
    """out (2, C) = the weight of observation o applied to J[row] (2, C): Wm[o] @ J[row] with
    ``use_wm``, else diag(w[o]) @ J[row]."""
    for c in range(J.shape[2]):
        if use_wm:
            out[0, c] = Wm[o, 0, 0] * J[row, 0, c] + Wm[o, 0, 1] * J[row, 1, c]
            out[1, c] = Wm[o, 1, 0] * J[row, 0, c] + Wm[o, 1, 1] * J[row, 1, c]
        else:
            out[0, c] = J[row, 0, c] * w[o, 0]
            out[1, c] = J[row, 1, c] * w[o, 1]


@njit(cache=True, error_model="numpy")
def normal_blocks(r, Jp, Jx, w, Wm, use_wm, img, free_obs, fp, n_img, n_free):
    """Blocks of JᵀWJ and Jᵀ(w ⊙ r): U (n, 6, 6), W per free observation (6, 3), V (m, 3, 3),
    gp (n, 6), gx (m, 3). ``w`` (N, 2) the gradient weights; with ``use_wm`` the 2 × 2 weight
    matrices ``Wm`` (N, 2, 2) (the loss's Hessian) weight the blocks instead of diag(w).
    ``free_obs`` (Nf,) the observations of free points, ``fp`` (Nf,) their points."""
    N = r.shape[0]
    U = np.zeros((n_img, 6, 6))
    gp = np.zeros((n_img, 6))
    HJ = np.empty((2, 6))
    for o in range(N):
        i = img[o]
        _weigh(Jp, o, o, w, Wm, use_wm, HJ)
        g0, g1 = w[o, 0] * r[o, 0], w[o, 1] * r[o, 1]
        for a in range(6):
            for b in range(6):
                U[i, a, b] += HJ[0, a] * Jp[o, 0, b] + HJ[1, a] * Jp[o, 1, b]
            gp[i, a] += Jp[o, 0, a] * g0 + Jp[o, 1, a] * g1
    Nf = free_obs.shape[0]
    Wb = np.empty((Nf, 6, 3))
    V = np.zeros((n_free, 3, 3))
    gx = np.zeros((n_free, 3))
    HX = np.empty((2, 3))
    for f in range(Nf):
        o = free_obs[f]
        p = fp[f]
        _weigh(Jx, f, o, w, Wm, use_wm, HX)
        g0, g1 = w[o, 0] * r[o, 0], w[o, 1] * r[o, 1]
        for a in range(6):
            for b in range(3):
                Wb[f, a, b] = Jp[o, 0, a] * HX[0, b] + Jp[o, 1, a] * HX[1, b]
        for a in range(3):
            for b in range(3):
                V[p, a, b] += Jx[f, 0, a] * HX[0, b] + Jx[f, 1, a] * HX[1, b]
            gx[p, a] += Jx[f, 0, a] * g0 + Jx[f, 1, a] * g1
    return U, Wb, V, gp, gx


@njit(cache=True, error_model="numpy")
def reduced_camera_system(U, Wb, Vinv, fi, fp, pt_order, pt_starts):
    """S = U − W V⁻¹ Wᵀ (6n × 6n) from the per-observation blocks: for each tie point, every pair
    of its observations adds −W_a V⁻¹ W_bᵀ at their images' block. ``fi``, ``fp`` (Nf,): image
    and point of each free observation; ``pt_order``/``pt_starts``: the free observations
    grouped by point (``bundle_solver.segments``)."""
    n = U.shape[0]
    S = np.zeros((6 * n, 6 * n))
    for i in range(n):
        for a in range(6):
            for b in range(6):
                S[6 * i + a, 6 * i + b] = U[i, a, b]
    Nf = fp.shape[0]
    m = Vinv.shape[0]
    G = np.empty((Nf, 6, 3))
    for f in range(Nf):
        p = fp[f]
        for a in range(6):
            for c in range(3):
                G[f, a, c] = (Wb[f, a, 0] * Vinv[p, 0, c] + Wb[f, a, 1] * Vinv[p, 1, c]
                              + Wb[f, a, 2] * Vinv[p, 2, c])
    for p in range(m):
        lo = pt_starts[p]
        hi = pt_starts[p + 1] if p + 1 < m else Nf
        for x in range(lo, hi):
            fa = pt_order[x]
            ia = 6 * fi[fa]
            for y in range(lo, hi):
                fb = pt_order[y]
                ib = 6 * fi[fb]
                for a in range(6):
                    for b in range(6):
                        S[ia + a, ib + b] -= (G[fa, a, 0] * Wb[fb, b, 0] + G[fa, a, 1] * Wb[fb, b, 1]
                                              + G[fa, a, 2] * Wb[fb, b, 2])
    return S
