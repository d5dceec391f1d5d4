"""The surface fit's basis: cubic B-splines in s (height along the axis) × a Fourier series in θ.

A radius ``r(θ, s) = Σ c_km B_k(s) F_m(θ)`` is linear in its coefficients: ``design`` gives the
rows of the least-squares problem (or of a derivative), ``evaluate`` the radius at scattered
points. ``band_columns`` adds a shear band's smooth step of horizontal slip; ``band_gains`` and
``search_band`` find the band plane whose step most lowers a smooth fit's misfit (for
``fit_surface(shear_band="auto")``). Lengths mm, angles radians.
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


def evaluate_grid(theta, s, knots, M, coef, ds=0, dth=0) -> np.ndarray:
    """``evaluate`` on the tensor grid s × θ (1-D ``s``, ``theta``): (len(s), len(θ)) = B C Fᵀ,
    the basis evaluated once per height and once per azimuth."""
    B, F = _bspline(s, knots, ds), _fourier(theta, M, dth)
    return B @ np.asarray(coef).reshape(B.shape[1], F.shape[1]) @ F.T


def design_grid_adjoint(weights, theta, s, knots, M) -> np.ndarray:
    """Σ_ij w_ij · design row at (θ_j, s_i) on the tensor grid s × θ (``weights`` (len(s),
    len(θ))): ``design(T, S).T @ w.ravel()`` computed as Bᵀ W F (k major, as ``design``)."""
    B, F = _bspline(s, knots), _fourier(theta, M)
    return (B.T @ np.asarray(weights, float) @ F).ravel()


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


def _band_step_values(theta, s, rho, planes) -> np.ndarray:
    """The smooth step S(d/w) of K planes (K × 4: s0, gx, gy, half width) at N points: K × N
    (``band_columns`` is S·(cos θ, sin θ))."""
    s0, gx, gy, w = (planes[:, i:i + 1] for i in range(4))
    c, sn = np.cos(theta)[None], np.sin(theta)[None]
    dist = (s[None] - s0 - rho * (gx * c + gy * sn)) / np.sqrt(1.0 + gx * gx + gy * gy)
    return _smooth_step(dist / w)


def band_gain_function(A, res, lhs_factor, theta, s, rho):
    """``band_gains`` for these data as a function of the planes alone: what does not depend on
    the plane (the slip columns' azimuth factors, L⁻¹ Aᵀ diag(cos θ) etc.) is computed once."""
    from scipy.linalg import solve_triangular
    factor, lower = lhs_factor
    c, sn = np.cos(theta), np.sin(theta)
    cr, sr = c * res, sn * res
    W3 = np.column_stack([c * c, c * sn, sn * sn])
    # lhs = L Lᵀ (or Uᵀ U): (AᵀB)ᵀ lhs⁻¹ (AᵀB) = ZᵀZ with Z = L⁻¹ Aᵀ B, and Aᵀ B = Aᵀ diag(cos θ) Uᵀ …
    AcT = np.vstack([(A * c[:, None]).T, (A * sn[:, None]).T])
    n = A.shape[1]
    G = np.vstack([solve_triangular(factor, AcT[:n], lower=lower, trans=0 if lower else 1),
                   solve_triangular(factor, AcT[n:], lower=lower, trans=0 if lower else 1)])

    def gains(planes) -> np.ndarray:
        U = _band_step_values(theta, s, rho, np.atleast_2d(planes))     # K × N
        q0, q1 = U @ cr, U @ sr
        D = (U * U) @ W3                                                # K × (00, 01, 11)
        Z = G @ U.T                                                     # 2n × K
        Zc, Zs = Z[:n], Z[n:]
        s00 = D[:, 0] - np.einsum("nk,nk->k", Zc, Zc)
        s01 = D[:, 1] - np.einsum("nk,nk->k", Zc, Zs)
        s11 = D[:, 2] - np.einsum("nk,nk->k", Zs, Zs)
        det = s00 * s11 - s01 * s01
        ok = det > 1e-12 * np.maximum(D[:, 0] * D[:, 2], 1e-300)
        quad = q0 * (s11 * q0 - s01 * q1) + q1 * (s00 * q1 - s01 * q0)
        return np.where(ok, quad / np.where(ok, det, 1.0), 0.0)
    return gains


def band_gains(A, res, lhs_factor, theta, s, rho, planes) -> np.ndarray:
    """How much each candidate shear band (K × 4 planes, as ``band_columns``) lowers a linear
    least-squares fit's objective, its two slip columns added to the design ``A`` (N × n) whose
    normal matrix (with any penalty or constraint rows) has the Cholesky factor ``lhs_factor``
    (``scipy.linalg.cho_factor``) and whose residuals are ``res``: qᵀ S⁻¹ q with q = Bᵀ res,
    S = BᵀB − (AᵀB)ᵀ lhs⁻¹ (AᵀB). The two columns are U·cos θ and U·sin θ (U the K × N
    steps): every product is a matrix product with U."""
    return band_gain_function(A, res, lhs_factor, theta, s, rho)(planes)


def _column_steps(theta, s, res, columns: int, w: float, s_range):
    """Per vertical line of targets (azimuths clustered): the height where a step of half width
    ``w`` best explains the residuals (after a cubic in s is taken out), and that gain."""
    order = np.argsort(theta)
    th = theta[order]
    cut = np.flatnonzero(np.diff(th) > 0.25 * 2 * np.pi / columns) + 1
    grid = np.arange(s_range[0] + 1.0, s_range[1] - 0.5, 0.5)
    out = []
    for idx in np.split(order, cut):
        if len(idx) < 6:
            continue
        sj, rj = s[idx], res[idx]
        P = np.vander((sj - sj.mean()) / 50.0, 4)
        Q = np.linalg.qr(P)[0]
        U = _smooth_step((sj[None] - grid[:, None]) / w)                 # G × n_j
        U = U - (U @ Q) @ Q.T
        g = (U @ rj) ** 2 / np.maximum(np.einsum("ij,ij->i", U, U), 1e-12)
        k = int(np.argmax(g))
        out.append((float(np.mean(theta[idx])), grid[k], g[k]))
    return np.array(out).reshape(-1, 3)


def _distinct_best(planes, gains, n: int) -> list[int]:
    """Indices of the ``n`` best planes that are ≥ 4 mm apart on the axis or ≥ 10° apart."""
    normal = np.column_stack([-planes[:, 1], -planes[:, 2], np.ones(len(planes))])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    chosen: list[int] = []
    for i in np.argsort(gains)[::-1]:
        if all(abs(planes[i, 0] - planes[j, 0]) > 4.0 or normal[i] @ normal[j] < np.cos(np.deg2rad(10.0))
               for j in chosen):
            chosen.append(int(i))
        if len(chosen) == n:
            break
    return chosen


def _planes(s0, dip_deg, az_deg, w) -> np.ndarray:
    """Planes (K × 4: s0, gx, gy, w) of every combination of heights, dips and dip directions."""
    S0, D, Z = (x.ravel() for x in np.meshgrid(s0, np.deg2rad(dip_deg), np.deg2rad(az_deg), indexing="ij"))
    return np.column_stack([S0, np.tan(D) * np.cos(Z), np.tan(D) * np.sin(Z), np.full(len(S0), w)])


def _grid_seeds(gain_of, s_range, w, n: int):
    """The ``n`` best distinct planes of a coarse grid (height on the axis every 4 mm, dip
    0–65°, dip direction every 30°), each then the best of a finer grid around it (± 2 mm,
    ± 5° of dip, ± 10° of direction): the gain's peak is ~1° of dip and ~1 mm wide."""
    def gains(planes):
        return np.concatenate([gain_of(planes[i:i + 256]) for i in range(0, len(planes), 256)])
    s0s = np.arange(s_range[0] + 2.0, s_range[1] - 1.0, 4.0)
    coarse = np.vstack([_planes(s0s, [0.0], [0.0], w),
                        _planes(s0s, [15.0, 30.0, 45.0, 55.0, 65.0], np.arange(0.0, 360.0, 30.0), w)])
    g = gains(coarse)
    seeds = []
    for i in _distinct_best(coarse, g, 2 * n):
        s0, gx, gy, _ = coarse[i]
        dip, az = np.rad2deg(np.arctan(np.hypot(gx, gy))), np.rad2deg(np.arctan2(gy, gx))
        fine = _planes(s0 + np.array([-2.0, -1.0, 0.0, 1.0, 2.0]), np.clip(dip + np.array([-5.0, -2.5, 0.0, 2.5, 5.0]), 0.0, 75.0),
                       az + np.array([-10.0, 0.0, 10.0]), w)
        gf = gains(fine)
        k = int(np.argmax(gf))
        seeds.append((gf[k], fine[k, :3]))
    seeds.sort(key=lambda t: -t[0])
    return [x for _, x in seeds[:n]]


def _column_seed(theta, s, res, columns, rho, s_range, w, tol_mm: float = 4.0):
    """A plane from the vertical lines of targets: each gives the height where a step best
    explains its residuals; the plane meets the membrane where s = s0 + ρ(gx cos θ + gy sin θ),
    a sinusoid in θ, found by consensus over every three lines (lines within ``tol_mm`` agree,
    weighted by their gain) and a weighted fit to them. None with < 3 lines."""
    from itertools import combinations
    cols = _column_steps(theta, s, res, columns, w, s_range)
    if len(cols) < 3:
        return None
    th, sb, g = cols.T
    M = np.column_stack([np.ones_like(th), rho * np.cos(th), rho * np.sin(th)])
    tri = np.array(list(combinations(range(len(th)), 3)))
    Mt = M[tri]                                                     # T × 3 × 3
    solvable = np.abs(np.linalg.det(Mt)) > 1e-9 * np.abs(Mt).max(axis=(1, 2)) ** 3
    if not solvable.any():
        return None
    X = np.linalg.solve(Mt[solvable], sb[tri[solvable]][..., None])[..., 0]     # T' × 3
    support = ((np.abs(X @ M.T - sb) < tol_mm) * g).sum(1)
    best = X[int(np.argmax(support))]
    inl = np.abs(M @ best - sb) < tol_mm
    return np.linalg.lstsq(M[inl] * np.sqrt(g[inl])[:, None], sb[inl] * np.sqrt(g[inl]), rcond=None)[0]


def search_band(A, res, lhs_factor, theta, s, rho, s_range, columns: int,
                half_width_mm: float = 2.5, grid_seeds: int = 3, min_share: float = 0.0,
                polish: int = 1):
    """The shear band plane (s0, gx, gy) of a slip step of the given half width that most
    lowers the fit's objective, and that gain: Nelder–Mead on the full gain (``band_gains``)
    from the ``grid_seeds`` best planes of a coarse grid and from the vertical lines' consensus
    plane, the best kept (the gain's peak is narrow: ~1° of dip, 1 mm of height). Frame
    lengths mm (the plane s = s0 + gx x + gy y). The half width is not fitted: a narrow step
    placed in a gap of the targets bends the surface there at no cost in residuals.
    ``min_share``: when no seed removes this share of the squared residuals, the best seed is
    returned without polishing (the caller will not accept a band that weak: on 16 sets a
    sheared specimen's best seed held ≥ 97 % of its final gain). ``polish``: how many of the
    best seeds Nelder–Mead starts from."""
    from scipy.optimize import minimize
    w = half_width_mm
    gain_of = band_gain_function(A, res, lhs_factor, theta, s, rho)
    seeds = _grid_seeds(gain_of, s_range, w, grid_seeds)
    col = _column_seed(theta, s, res, columns, rho, s_range, w)
    if col is not None:
        seeds.append(col)
    if not seeds:
        return (0.0, 0.0, 0.0, w), 0.0
    g0 = gain_of(np.array([[*x, w] for x in seeds]))
    if g0.max() < min_share * float(res @ res):
        k = int(np.argmax(g0))
        return (float(seeds[k][0]), float(seeds[k][1]), float(seeds[k][2]), w), float(g0[k])
    # polish the best seeds only: on 16 sets the best seed held 97–100 % of the final gain
    seeds = [seeds[k] for k in np.argsort(g0)[::-1][:polish]]

    def neg(x):
        return -float(gain_of(np.array([[*x, w]]))[0])

    best = (np.zeros(3), 0.0)
    for x0 in seeds:
        opt = minimize(neg, x0, method="Nelder-Mead",
                       options=dict(xatol=1e-3, fatol=1e-10, maxiter=150,
                                    initial_simplex=x0 + np.vstack([np.zeros(3), np.diag([1.0, 0.05, 0.05])])))
        if -opt.fun > best[1]:
            best = (opt.x, -float(opt.fun))
    x, gain = best
    return (float(x[0]), float(x[1]), float(x[2]), w), gain
