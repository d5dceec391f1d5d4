"""The compiled bundle loops (recon.bundle_kernels, through recon.bundle_solver.BundleProblem)
against the numpy array code they replaced (transcribed below as the reference, unchanged but
for names), on a synthetic problem: residuals, Jacobians, normal-equation blocks (plain and
loss-Hessian weights) and the reduced camera system."""
from __future__ import annotations

import numpy as np
import pytest

from recon.bundle_solver import BundleProblem, exp_so3, sum_by
from recon.camera import CameraModel


# ---- reference: the numpy implementation before recon.bundle_kernels ------------------------

def project(camera, xc, jacobian):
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


def ref_residuals(prob, R, t, X, jacobian=False):
    prob.Xo[prob.free] = X[prob.fp]
    Ri = R[prob.img]
    a = np.einsum("nij,nj->ni", Ri, prob.Xo)
    uv, A = project(prob.camera, a + t[prob.img], jacobian)
    r = uv - prob.uv
    if not jacobian:
        return r, None, None
    Jp = np.empty((len(r), 2, 6))
    Jp[:, :, 0] = a[:, None, 1] * A[:, :, 2] - a[:, None, 2] * A[:, :, 1]
    Jp[:, :, 1] = a[:, None, 2] * A[:, :, 0] - a[:, None, 0] * A[:, :, 2]
    Jp[:, :, 2] = a[:, None, 0] * A[:, :, 1] - a[:, None, 1] * A[:, :, 0]
    Jp[:, :, 3:] = A
    Jx = A[prob.free] @ Ri[prob.free]
    return r, Jp, Jx


def ref_normal_equations(prob, r, Jp, Jx, w, Wm=None):
    n, m, f = prob.n_img, prob.n_free, prob.free
    HJp = Jp * w[:, :, None] if Wm is None else Wm @ Jp
    g = (w * r).reshape(-1)
    Jflat, HJflat = Jp.reshape(-1, 6), HJp.reshape(-1, 6)
    U, gp = np.zeros((n, 6, 6)), np.zeros((n, 6))
    ends = np.append(prob.img_starts[1:], len(r))
    for i, (a, b) in enumerate(zip(2 * prob.img_starts, 2 * ends)):
        U[i] = HJflat[a:b].T @ Jflat[a:b]
        gp[i] = Jflat[a:b].T @ g[a:b]
    HJx = Jx * w[f, :, None] if Wm is None else Wm[f] @ Jx
    JxT = Jx.transpose(0, 2, 1)
    Wb = Jp[f].transpose(0, 2, 1) @ HJx
    V = sum_by(JxT @ HJx, prob.pt_order, prob.pt_starts, m)
    gx = sum_by((JxT @ (w * r)[f][:, :, None])[:, :, 0], prob.pt_order, prob.pt_starts, m)
    return U, Wb, V, gp, gx


def ref_schur(prob, U, Wb, Vinv):
    n = prob.n_img
    M = np.linalg.cholesky(Vinv)
    G = prob.dense(Wb @ M[prob.fp])
    S = -(G @ G.T)
    S.reshape(n, 6, n, 6)[np.arange(n), :, np.arange(n), :] += U
    return S


# ---- a synthetic problem: a ring of cameras round known and free points -------------------

@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(3)
    cam = CameraModel(2464, 1632, 5480.0, 5470.0, 1231.5, 815.5, k1=-0.09, k2=0.12, p1=2e-4,
                      p2=-1.5e-4, k3=0.01)
    n, n_known, n_free = 9, 40, 60
    known = rng.uniform([-60, -60, 0], [60, 60, 150], (n_known, 3))
    free = rng.uniform([-60, -60, 0], [60, 60, 150], (n_free, 3))
    Rs, ts, img, pt = [], [], [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        C = np.array([700 * np.cos(a), 700 * np.sin(a), 75.0 + 20 * np.sin(3 * a)])
        z = -C / np.linalg.norm(C)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        R = exp_so3(rng.normal(0, 0.01, (1, 3)))[0] @ R
        Rs.append(R)
        ts.append(-R @ C)
        # each image sees a random subset of both kinds (some free points in ≥ 2 images)
        for k in rng.choice(n_known, 25, replace=False):
            img.append(i), pt.append(-k - 1)
        for k in rng.choice(n_free, 30, replace=False):
            img.append(i), pt.append(k)
    R, t, img, pt = np.array(Rs), np.array(ts), np.array(img), np.array(pt)
    uv = np.zeros((len(img), 2))
    prob = BundleProblem(cam, img, pt, uv, n, known, n_free)
    r0, _, _ = ref_residuals(prob, R, t, free)
    prob.uv[:] = -r0 + rng.normal(0, 0.3, r0.shape)      # observations: projections + noise
    return prob, R, t, free + rng.normal(0, 0.05, free.shape), rng


def test_residuals_and_jacobians_match_the_array_code(problem):
    prob, R, t, X, _ = problem
    got = prob.residuals(R, t, X, jacobian=True)
    ref = ref_residuals(prob, R, t, X, jacobian=True)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-9)
    r_only, none1, none2 = prob.residuals(R, t, X, jacobian=False)
    np.testing.assert_allclose(r_only, ref[0], rtol=1e-12, atol=1e-9)
    assert none1 is None and none2 is None
    assert np.abs(ref[0]).max() > 0.1                        # not a trivial problem


@pytest.mark.parametrize("hessian", [False, True])
def test_normal_blocks_match_the_array_code(problem, hessian):
    prob, R, t, X, rng = problem
    r, Jp, Jx = prob.residuals(R, t, X, jacobian=True)
    w = rng.uniform(0.3, 1.0, r.shape)
    Wm = None
    if hessian:
        B = rng.normal(0, 0.3, (len(r), 2, 2))
        Wm = np.eye(2) + B @ B.transpose(0, 2, 1)
    got = prob.normal_equations(r, Jp, Jx, w, Wm)
    ref = ref_normal_equations(prob, r, Jp, Jx, w, Wm)
    for name, g, e in zip(("U", "W", "V", "gp", "gx"), got, ref):
        scale = np.abs(e).max()
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-12 * scale, err_msg=name)


def test_reduced_camera_system_matches_the_dense_product(problem):
    prob, R, t, X, rng = problem
    r, Jp, Jx = prob.residuals(R, t, X, jacobian=True)
    U, Wb, V, _, _ = prob.normal_equations(r, Jp, Jx, np.ones_like(r))
    Vinv = np.linalg.inv(V + 1e-3 * np.eye(3))
    got, ref = prob.schur(U, Wb, Vinv), ref_schur(prob, U, Wb, Vinv)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    assert np.abs(ref - np.kron(np.eye(prob.n_img), np.ones((6, 6))) * ref).max() > 0  # coupled
