"""The acrylic cell as the paper's quadric of revolution (Eq. 7, 11–13, 21), and its fit.

Local frame: z' along the cell axis; a wall is ``x'^2 + y'^2 = A z'^2 + B z' + C`` (the paper
names the axis Y'; only the letters differ). Global = ``centre + R @ local``. The paper places
the frame with 9 numbers (A, B, C, X_R, Y_R, Z_R, ω', φ', κ'); two of them are gauge freedoms
of a surface of revolution — κ' (a turn about the axis) and the centre's position along the
axis (a shift re-expresses A, B, C) — so the fit estimates 7: A, B, C, the centre's x and y at
a fixed global height ``z_ref``, and two tilt angles. Lengths mm, angles rad unless named _deg.

Inner wall: the paper's assumption (Eq. 21) is the same A, B with C → (√C − t)², t the wall
thickness. That is not a constant-thickness offset when A, B ≠ 0, and a real tube under
pressure thins (its inner wall expands more): an explicit inner quadric may be given instead.

Sticker centres: a square sticker of side w wrapped on a wall of radius r has its four corners
on the wall, but their diagonals cross on the chord plane, r(1 − cos(w/2r)) ≈ w²/8r inside it
(0.074 mm for 7 mm on 82.5 mm). Fit corners, or pass ``marker_mm`` to fit diagonal centres
with that offset modelled (`sticker_centre_on_wall` moves them onto the wall instead).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from recon.rig import CellNominal


@dataclass(frozen=True)
class WallSurface:
    """One wall, r(z')² = A z'² + B z' + C in the cell's local frame (mm)."""

    A: float
    B: float
    C: float

    def s(self, z):
        return self.A * z * z + self.B * z + self.C

    def radius(self, z):
        return np.sqrt(self.s(z))


def tilt_rotation(tilt_x: float, tilt_y: float) -> np.ndarray:
    """Local → global rotation for the rotation vector (tilt_x, tilt_y, 0) (Rodrigues).

    Its third column, the axis, is ≈ (tilt_y, −tilt_x, 1) for small angles."""
    w = np.array([tilt_x, tilt_y, 0.0])
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


@dataclass(frozen=True)
class CellQuadric:
    """The cell: outer wall quadric, its placement and wall thickness (mm).

    ``inner_abc`` (A, B, C) overrides the paper's inner wall (Eq. 21) when the inner wall is known
    separately. ``z_range_mm`` (global heights of the tube's ends) bounds where a ray may cross a
    wall; None means unbounded."""

    A: float
    B: float
    C: float
    centre: np.ndarray
    R: np.ndarray
    wall_mm: float
    inner_abc: tuple[float, float, float] | None = None
    z_range_mm: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", np.asarray(self.centre, float).reshape(3))
        object.__setattr__(self, "R", np.asarray(self.R, float).reshape(3, 3))
        if not self.C > 0:
            raise ValueError(f"cell quadric C = {self.C}: expected a positive radius² (mm²)")
        if not 0 < self.wall_mm < np.sqrt(self.C):
            raise ValueError(f"wall_mm = {self.wall_mm}: expected between 0 and the radius "
                             f"{np.sqrt(self.C):.2f} mm")

    # -- walls ------------------------------------------------------------------------------
    def outer(self) -> WallSurface:
        return WallSurface(self.A, self.B, self.C)

    def inner(self) -> WallSurface:
        """Inner wall: ``inner_abc`` if given, else the paper's Eq. 21 (same A, B; C → (√C − t)²)."""
        if self.inner_abc is not None:
            return WallSurface(*(float(v) for v in self.inner_abc))
        return WallSurface(self.A, self.B, (np.sqrt(self.C) - self.wall_mm) ** 2)

    # -- frames -----------------------------------------------------------------------------
    @property
    def axis(self) -> np.ndarray:
        """Unit axis direction in global coordinates (local z')."""
        return self.R[:, 2]

    @property
    def tilt_deg(self) -> float:
        """Angle between the cell axis and the global z axis (degrees)."""
        return float(np.degrees(np.arccos(np.clip(abs(self.axis[2]), -1.0, 1.0))))

    def to_local(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, float) - self.centre) @ self.R

    def to_global(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, float) @ self.R.T + self.centre

    def axial_of_height(self, z_global) -> np.ndarray:
        """Local z' of the axis point at global height z."""
        return (np.asarray(z_global, float) - self.centre[2]) / self.axis[2]

    def radius_profile(self, z_global, wall: str = "outer") -> np.ndarray:
        """Wall radius (mm) at the axis points of the given global heights."""
        surf = self.outer() if wall == "outer" else self.inner()
        return surf.radius(self.axial_of_height(z_global))

    # -- re-expression ----------------------------------------------------------------------
    def recentred(self, z_ref: float) -> "CellQuadric":
        """The same surfaces with the centre moved along the axis to global height ``z_ref`` and
        the axis pointing up (the fit's gauge: compare parameters only in one gauge)."""
        R = self.R.copy()
        if R[2, 2] < 0:  # flip the axis: z' → −z' reverses B
            R = R @ np.diag([1.0, -1.0, -1.0])
            sgn = -1.0
        else:
            sgn = 1.0
        a = R[:, 2]
        s_old = (z_ref - self.centre[2]) / a[2]  # along the new axis from the old centre

        def shift(A, B, C):
            B = sgn * B
            return A, 2 * A * s_old + B, A * s_old * s_old + B * s_old + C

        A, B, C = shift(self.A, self.B, self.C)
        inner = None if self.inner_abc is None else tuple(float(v) for v in shift(*self.inner_abc))
        return replace(self, A=float(A), B=float(B), C=float(C), centre=self.centre + s_old * a,
                       R=R, inner_abc=inner)

    def params(self, z_ref: float | None = None) -> np.ndarray:
        """(A, B, C, centre x, centre y, tilt_x, tilt_y): the 7 free parameters at height z_ref
        (default: the current centre's height)."""
        c = self.recentred(self.centre[2] if z_ref is None else z_ref)
        a = c.axis
        # rotation vector (tx, ty, 0) whose rotation maps e_z onto a
        th = np.arccos(np.clip(a[2], -1, 1))
        s = np.hypot(a[0], a[1])
        tx, ty = (0.0, 0.0) if s < 1e-15 else (-a[1] / s * th, a[0] / s * th)
        return np.array([c.A, c.B, c.C, c.centre[0], c.centre[1], tx, ty])

    def with_params(self, p, z_ref: float) -> "CellQuadric":
        """A cell from 7 parameters (see ``params``); an explicit inner wall keeps its radial
        offset from the outer one and its A, B differences."""
        p = np.asarray(p, float)
        inner = None
        if self.inner_abc is not None:
            cur = self.recentred(z_ref)
            Ai, Bi, Ci = cur.inner_abc
            dr = np.sqrt(Ci) - np.sqrt(cur.C)
            inner = (Ai + p[0] - cur.A, Bi + p[1] - cur.B, (np.sqrt(p[2]) + dr) ** 2)
        return replace(self, A=float(p[0]), B=float(p[1]), C=float(p[2]),
                       centre=np.array([p[3], p[4], z_ref]), R=tilt_rotation(p[5], p[6]),
                       inner_abc=inner)

    @staticmethod
    def from_nominal(nominal: CellNominal, z_ref: float | None = None) -> "CellQuadric":
        """The nominal straight cell (A = B = 0, vertical axis at ``axis_xy_mm``)."""
        z = float(np.mean(nominal.z_range_mm)) if z_ref is None else float(z_ref)
        return CellQuadric(0.0, 0.0, nominal.outer_radius_mm ** 2,
                           np.array([*nominal.axis_xy_mm, z]), np.eye(3), nominal.wall_mm,
                           z_range_mm=tuple(nominal.z_range_mm))


# ----------------------------------------------------------------------------------------------
# Distances and sticker sagitta
# ----------------------------------------------------------------------------------------------
def _radial_terms(local: np.ndarray, A, B, C):
    z = local[:, 2]
    r = np.hypot(local[:, 0], local[:, 1])
    s = A * z * z + B * z + C
    rho = np.sqrt(np.maximum(s, 1e-12))
    drho = (2 * A * z + B) / (2 * rho)
    return r, rho, drho


def wall_distance(points: np.ndarray, cell: CellQuadric, wall: str = "outer") -> np.ndarray:
    """Signed distance (mm, + outside) of global points from a wall, to first order in the
    wall's slope (exact for a cylinder; the slope of a cell wall is < 1e-2)."""
    surf = cell.outer() if wall == "outer" else cell.inner()
    r, rho, drho = _radial_terms(cell.to_local(np.atleast_2d(points)), surf.A, surf.B, surf.C)
    return (r - rho) / np.sqrt(1 + drho * drho)


def sticker_sagitta(radius_mm, marker_mm: float, A: float = 0.0, drho=0.0) -> np.ndarray:
    """How far inside the wall (mm) the diagonal centre of a wrapped square sticker lies:
    circumferential chord r(1 − cos(w/2r)) plus the axial chord w²/8 · (−r'') (barrel, A < 0)."""
    r = np.asarray(radius_mm, float)
    w = float(marker_mm)
    rpp = (A - np.asarray(drho) ** 2) / r  # d²r/dz'² from r² = A z² + B z + C
    return r * (1 - np.cos(w / (2 * r))) - w * w / 8 * rpp


def sticker_centre_on_wall(centres: np.ndarray, cell: CellQuadric, marker_mm: float) -> np.ndarray:
    """Move measured sticker centres (diagonal crossings, on the chord plane) outward along the
    wall normal by the sagitta, onto the outer wall where the printed centre is."""
    X = np.atleast_2d(np.asarray(centres, float))
    loc = cell.to_local(X)
    r, rho, drho = _radial_terms(loc, cell.A, cell.B, cell.C)
    n = np.column_stack([loc[:, 0] / r, loc[:, 1] / r, -drho])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return cell.to_global(loc + sticker_sagitta(rho, marker_mm, cell.A, drho)[:, None] * n)


# ----------------------------------------------------------------------------------------------
# Fit (Eq. 12–13)
# ----------------------------------------------------------------------------------------------
def fit_cell_quadric(points: np.ndarray, nominal: CellNominal, weights: np.ndarray | None = None,
                     marker_mm: float | None = None, z_ref_mm: float | None = None,
                     robust_scale_mm: float = 0.05, profile_heights_mm=None,
                     ) -> tuple[CellQuadric, np.ndarray, dict]:
    """Least-squares fit of the outer wall to global points (N, 3) on it (mm).

    Points are sticker corners (on the wall) or, with ``marker_mm``, sticker diagonal centres
    (a sagitta inside the wall, modelled). Initialised from the nominal axis; soft-L1 robust
    loss with scale ``robust_scale_mm``, then points beyond 5 robust standard deviations are
    dropped (counted in the report) and the rest refitted by least squares; ``weights`` (N,)
    multiply the residuals. The centre is
    placed at global height ``z_ref_mm`` (default the middle of the nominal tube).

    Returns (cell, residuals_mm (N,) signed normal distances, report dict)."""
    X = np.asarray(points, float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"points: shape {X.shape}, expected (N, 3) mm")
    ok = np.all(np.isfinite(X), axis=1)
    if ok.sum() < 12:
        raise ValueError(f"fit_cell_quadric: {ok.sum()} finite points; need at least 12 spread "
                         "round the cell and along it to fix 7 parameters")
    w = np.ones(len(X)) if weights is None else np.asarray(weights, float)
    z_ref = float(np.mean(nominal.z_range_mm)) if z_ref_mm is None else float(z_ref_mm)
    start = CellQuadric.from_nominal(nominal, z_ref)

    def model(p):
        return start.with_params(p, z_ref)

    def resid(p, Xs, ws):
        c = model(p)
        loc = c.to_local(Xs)
        r, rho, drho = _radial_terms(loc, p[0], p[1], p[2])
        d = (r - rho) / np.sqrt(1 + drho * drho)
        if marker_mm is not None:
            d = d + sticker_sagitta(rho, marker_mm, p[0], drho)
        return ws * d

    # scale the unknowns so one unit is ~1 mm of wall movement over the tube
    L = 0.5 * (nominal.z_range_mm[1] - nominal.z_range_mm[0])
    r0 = nominal.outer_radius_mm
    x_scale = np.array([2 * r0 / L ** 2, 2 * r0 / L, 2 * r0, 1.0, 1.0, 1.0 / L, 1.0 / L])
    p0 = start.params(z_ref)
    sol = least_squares(resid, p0, args=(X[ok], w[ok]), x_scale=x_scale, loss="soft_l1",
                        f_scale=robust_scale_mm, xtol=1e-14, ftol=1e-14, gtol=1e-14,
                        max_nfev=200)
    # then drop the outliers the robust fit exposed and refit the inliers by plain least
    # squares (soft-L1 still lets gross outliers pull by a few µm)
    rr = resid(sol.x, X[ok], np.ones(ok.sum()))
    mad = 1.4826 * np.median(np.abs(rr - np.median(rr)))
    inlier = np.abs(rr) <= max(5 * mad, 1e-6)
    if inlier.sum() >= 12:
        sol = least_squares(resid, sol.x, args=(X[ok][inlier], w[ok][inlier]), x_scale=x_scale,
                            xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=100)
    cell = model(sol.x)
    residuals = np.full(len(X), np.nan)
    residuals[ok] = resid(sol.x, X[ok], np.ones(ok.sum()))
    rr = residuals[ok]

    # standard uncertainties from the inliers' Jacobian
    J = sol.jac
    s2 = float(np.sum((w[ok] * rr)[inlier] ** 2) / max(int(inlier.sum()) - 7, 1))
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
        sig = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        cov, sig = None, np.full(7, np.nan)
    heights = (np.linspace(*nominal.z_range_mm, 7) if profile_heights_mm is None
               else np.asarray(profile_heights_mm, float))
    a = cell.axis
    report = {
        "A": cell.A, "B": cell.B, "C": cell.C, "centre_mm": cell.centre.tolist(),
        "z_ref_mm": z_ref, "axis": a.tolist(), "tilt_deg": cell.tilt_deg,
        "tilt_azimuth_deg": float(np.degrees(np.arctan2(a[1], a[0]))),
        "radius_profile": {"z_mm": heights.tolist(),
                           "outer_mm": cell.radius_profile(heights).tolist(),
                           "inner_mm": cell.radius_profile(heights, "inner").tolist()},
        "rms_mm": float(np.sqrt(np.mean(rr ** 2))),
        "rms_inliers_mm": float(np.sqrt(np.mean(rr[inlier] ** 2))),
        "max_abs_mm": float(np.max(np.abs(rr))),
        "n_points": int(ok.sum()), "n_outliers": int((~inlier).sum()),
        "params": sol.x.tolist(),
        "param_names": ["A", "B", "C", "centre_x_mm", "centre_y_mm", "tilt_x_rad", "tilt_y_rad"],
        "param_sigma": sig.tolist(), "param_cov": None if cov is None else cov.tolist(),
        "inner_wall": "explicit" if cell.inner_abc is not None else "paper Eq. 21 (√C − t)²",
        "centres_sagitta_modelled": marker_mm is not None,
        "converged": bool(sol.success), "nfev": int(sol.nfev),
    }
    return cell, residuals, report
