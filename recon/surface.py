"""Soil surface, volume and horizontal sections from the membrane targets' 3D points.

One smooth closed surface is fitted to every membrane target at once, in a specimen frame whose
axis is the end faces' normal: the outer membrane radius ``r(θ, s) = Σ c_km B_k(s) F_m(θ)``, a
Fourier series in θ (order from the column count) times cubic B-splines in s (height along the
axis, knots over the whole soil height), by one regularised linear least squares. Membrane
targets ARE on the membrane's outer surface (marker centres after the chord-plane correction).

Membrane thickness: incompressible, ``t = t0 / (λθ λz)`` (normal thickness), with
- λθ = r_in / R0: hoop stretch of the membrane's inner surface, R0 = the nominal initial soil
  radius, on which the membrane is assumed to sit unstretched. Taking the inner surface makes
  ``(r_out² − r_in²) λz`` equal to the unstretched annulus ``(R0 + t0)² − R0²`` up to O(t0²·ε),
  i.e. the exact incompressible shell; the outer-surface ratio r_out / (R0 + t0) would differ by
  2 t0 ε / R0 (≈ 1.4e-5 of the volume at ε = 5 %). r_in solves a quadratic (see
  ``SurfaceModel.soil_radius``).
- λz = (ds/dZ) · √(1 + r_s²): meridional stretch, ds/dZ from a smooth fit of the targets'
  heights s against their layout heights Z on the unstretched membrane (ring heights or sheet
  rows), anchored at Z = 0 and Z = H0 on the end faces (the platens hold the membrane). The
  shell's volume ∫∫ t·sec·r dθ ds then equals 2π R0 t0 H0, the unstretched membrane's, however
  the stretch is distributed: the volume depends on t0 and R0, not on the local λz (which only
  shapes the sections).
The soil surface is then ``r_in = r_out − t · sec`` at the same (θ, s), sec = 1 / (n · e_r): the
radial distance between two surfaces a normal distance t apart.

Ends: the pedestal's and cap's marker rings give each end face (plane fitted to the ring's
centres, its normal, shifted by the layout's offset) and its radius. In the gaps between the
last target rows and the end faces, the spline is constrained (heavily weighted rows) to meet
the platen: the soil radius at an end face = ring surface radius − t0 (markers on a
membrane-covered platen, or a platen as large as the unstretched membrane; override with
``end_radius_offset_mm``). Over an 8–12 mm gap the barrel departs from the platen by ~0.1 mm
at the last row; the constrained cubic follows sin²-like growth to a few µm, ~1e-5 of the
volume (measured in tests/test_recon_surface.py).

Marker centres (the intersection of the imaged corners' diagonals) lie on the corners' chord
plane, a sagitta ½(κ_w a² + κ_h b²) inside a curved surface (~0.13 mm for a 6 mm marker on a
36 mm radius): ``marker_centre_to_surface`` moves them out along the normal; fit_surface iterates
it with the fitted surface's curvature, for an ArUco membrane and for the platen rings.

Shear bands: a band narrower than the rows' spacing (the simulated sand: 4 mm wide, rows 9–12
mm apart) cannot be resolved by a smooth surface; at 0.6 mm slip that limits the volume to
~±0.007 % from exact points. Given the band's plane (``shear_band``: e.g. from local strains),
a smooth step of the horizontal slip is added and the error drops to ~0.004 %.

Volume: ∫∫ r_in²/2 dθ ds between the end planes, Gauss–Legendre per knot interval in s and the
periodic trapezoid rule in θ (exact for the Fourier order), plus the wedge of an end plane that
is not perpendicular to the axis. Lengths mm, angles radians.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.polynomial.legendre import leggauss
from scipy.interpolate import BSpline

from recon.rig import SpecimenNominal
from recon.targets import CharucoSheet, MarkerRing, TargetLayout


# ---- small geometry -------------------------------------------------------------------------
def marker_centre_to_surface(centres: np.ndarray, normals: np.ndarray, half_width_mm,
                             curvature_width, half_height_mm=0.0, curvature_height=0.0) -> np.ndarray:
    """Move marker centres from the corners' chord plane onto the surface (mm, N × 3).

    A marker's measured centre is the intersection of its corners' diagonals, which for a marker
    bent over a convex surface lies a sagitta inside it. Per direction (width, height) the
    sagitta of an arc of half-length ``a`` and normal curvature ``κ`` (1/mm, > 0 convex) is
    (1 − cos κa)/κ ≈ κa²/2; the two add. ``normals`` are unit outward normals; arguments
    broadcast over the N markers.
    """
    def sag(a, k):
        a, k = np.asarray(a, float), np.asarray(k, float)
        small = np.abs(k * a) < 1e-6
        ks = np.where(small, 1.0, k)
        return np.where(small, 0.5 * k * a * a, (1.0 - np.cos(ks * a)) / ks)

    s = sag(half_width_mm, curvature_width) + sag(half_height_mm, curvature_height)
    return np.asarray(centres, float) + np.asarray(s)[..., None] * np.asarray(normals, float)


@dataclass(frozen=True)
class EndFace:
    """The pedestal's top face or the cap's bottom face, located from its marker ring."""

    centre: np.ndarray        # global mm, on the axis of the ring
    normal: np.ndarray        # unit, pointing up the specimen (pedestal → cap)
    ring_radius_mm: float     # radius of the ring markers' surface (after the sagitta correction)
    ring_rms_mm: float        # RMS distance of the ring points from the fitted circle
    n_markers: int
    measured: bool            # False: placed from nominal data (a warning says so)


def fit_ring(centres: np.ndarray, up: np.ndarray | None = None):
    """Plane and circle through ring points (N × 3, N ≥ 3): (centre, unit normal, radius, rms)."""
    p = np.asarray(centres, float)
    c0 = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c0)
    n = vt[2]
    if up is not None and n @ up < 0:
        n = -n
    u, v = vt[0], vt[1]
    x, y = (p - c0) @ u, (p - c0) @ v
    # algebraic (Kåsa) circle then Gauss–Newton on the geometric distance
    A = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    a, b, c = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
    par = np.array([a, b, np.sqrt(max(c + a * a + b * b, 1e-12))])
    for _ in range(5):
        dx, dy = x - par[0], y - par[1]
        d = np.hypot(dx, dy)
        J = np.column_stack([-dx / d, -dy / d, -np.ones_like(d)])
        par = par - np.linalg.lstsq(J, d - par[2], rcond=None)[0]
    d = np.hypot(x - par[0], y - par[1]) - par[2]
    h = (p - c0) @ n
    rms = float(np.sqrt(np.mean(d * d + h * h)))
    return c0 + par[0] * u + par[1] * v, n, float(par[2]), rms


# ---- layout: material coordinates of the membrane targets ------------------------------------
@dataclass(frozen=True)
class _Target:
    key: str
    kind: Literal["marker", "corner"]
    Z: float          # height on the unstretched membrane above the bottom end face (mm)
    row: int          # row (ring) index, bottom = 0, for the faceted mesh
    half: float       # marker half size (mm), 0 for corners


@lru_cache(maxsize=8)
def _charuco_geometry(sheet: CharucoSheet, dictionary: str):
    import cv2
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    ids = np.arange(sheet.first_id, sheet.first_id + sheet.n_markers, dtype=np.int32)
    board = cv2.aruco.CharucoBoard((sheet.squares_x, sheet.squares_y), sheet.square_mm,
                                   sheet.marker_mm, d, ids)
    obj = np.array(board.getObjPoints(), dtype=float)[:, :, :2]
    board_ids = np.array(board.getIds()).ravel().astype(int)
    chess = np.array(board.getChessboardCorners(), dtype=float)[:, :2]
    return board_ids, obj.mean(axis=1), chess


def membrane_targets(layout: TargetLayout) -> dict[str, _Target]:
    """Every membrane target of the layout, keyed as in the points dict."""
    out: dict[str, _Target] = {}
    if layout.membrane_style == "aruco":
        g = layout.membrane_aruco
        Zs = g.ring_heights_mm()
        for i in g.ids:
            ring = (i - g.first_id) // g.columns
            out[f"marker:{i}"] = _Target(f"marker:{i}", "marker", float(Zs[ring]), ring, g.marker_mm / 2)
    else:
        cs = layout.membrane_charuco
        board_ids, centres, chess = _charuco_geometry(cs, layout.dictionary)
        z_top = cs.z_bottom_mm + cs.height_mm
        for i, c in zip(board_ids, centres):
            out[f"marker:{i}"] = _Target(f"marker:{i}", "marker", float(z_top - c[1]),
                                         -1, cs.marker_mm / 2)
        rows = cs.squares_y - 1
        for i, c in enumerate(chess):
            row = rows - 1 - int(round(c[1] / cs.square_mm)) + 1   # bottom inner row = 0
            out[f"corner:{i}"] = _Target(f"corner:{i}", "corner", float(z_top - c[1]), row, 0.0)
    # the four corners of every membrane marker ("marker:<id>:<k>", OpenCV order: top-left,
    # top-right, bottom-right, bottom-left) are points ON the surface, at known heights
    for key, t in list(out.items()):
        if t.kind == "marker":
            for k, dz in enumerate((t.half, t.half, -t.half, -t.half)):
                out[f"{key}:{k}"] = _Target(f"{key}:{k}", "corner", t.Z + dz, -1, 0.0)
    return out


# ---- tensor basis: cubic B-splines in s × Fourier in θ ---------------------------------------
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


def _design(theta, s, knots, M, ds=0, dth=0) -> np.ndarray:
    B, F = _bspline(s, knots, ds), _fourier(theta, M, dth)
    return (B[:, :, None] * F[:, None, :]).reshape(len(B), -1)


def _evaluate(theta, s, knots, M, coef, ds=0, dth=0) -> np.ndarray:
    """Σ c_km B_k^(ds)(s) F_m^(dth)(θ) at scattered points (any shape, broadcast)."""
    theta, s = np.broadcast_arrays(np.asarray(theta, float), np.asarray(s, float))
    B, F = _bspline(s, knots, ds), _fourier(theta, M, dth)
    C = np.asarray(coef).reshape(B.shape[1], F.shape[1])
    return np.einsum("if,if->i", B @ C, F).reshape(theta.shape)


def _smooth_step(x: np.ndarray) -> np.ndarray:
    t = np.clip(0.5 * (x + 1.0), 0.0, 1.0)
    return t * t * t * (t * (6 * t - 15) + 10)


def _band_columns(theta, s, rho, band) -> np.ndarray:
    """Radial effect of a horizontal slip (x, y) of the soil above the plane
    s = s0 + gx·x + gy·y, across a band of the given half width: S(d/w)·(cos θ, sin θ)."""
    s0, gx, gy, w = band
    theta, s, rho = np.broadcast_arrays(*(np.asarray(v, float) for v in (theta, s, rho)))
    c, sn = np.cos(theta), np.sin(theta)
    dist = (s - s0 - rho * (gx * c + gy * sn)) / np.sqrt(1.0 + gx * gx + gy * gy)
    S = _smooth_step(dist / w)
    return np.stack([S * c, S * sn], axis=-1)


def _knots(lo: float, hi: float, n_intervals: int) -> np.ndarray:
    inner = np.linspace(lo, hi, n_intervals + 1)
    return np.concatenate([[lo] * 3, inner, [hi] * 3])


# ---- the model -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SurfaceModel:
    """The fitted membrane and soil surfaces in the specimen frame.

    Frame: global X = axis_point + ρ(cos θ e1 + sin θ e2) + s axis_dir; e1 is global x made
    perpendicular to the axis. s runs from s_bottom (pedestal top face on the axis) to s_top.
    """

    axis_point: np.ndarray
    axis_dir: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    knots: np.ndarray
    order: int
    coef: np.ndarray            # outer radius coefficients, (n_s · (2M+1),)
    map_knots: np.ndarray
    map_order: int
    map_coef: np.ndarray        # layout height Z(θ, s) of the membrane's material points
    bottom: EndFace
    top: EndFace
    R0_mm: float                # reference (unstretched inner) radius of the membrane
    t0_mm: float                # unstretched membrane thickness
    band: tuple[float, float, float, float] | None = None   # shear band (s0, gx, gy, half width)
    band_coef: tuple[float, float] = (0.0, 0.0)              # horizontal slip (x, y) of the part above

    # frame
    def to_frame(self, X: np.ndarray):
        """Global points (N × 3) → (θ, s, ρ)."""
        d = np.asarray(X, float) - self.axis_point
        x, y, s = d @ self.e1, d @ self.e2, d @ self.axis_dir
        return np.arctan2(y, x), s, np.hypot(x, y)

    def to_global(self, theta, s, rho) -> np.ndarray:
        theta, s, rho = np.broadcast_arrays(*(np.asarray(a, float) for a in (theta, s, rho)))
        return (self.axis_point + (rho * np.cos(theta))[..., None] * self.e1
                + (rho * np.sin(theta))[..., None] * self.e2 + s[..., None] * self.axis_dir)

    def end_plane_s(self, face: EndFace, theta, rho):
        """s of the end face's plane at (θ, ρ): s_c + ρ g(θ)."""
        n = face.normal
        dn = self.axis_dir @ n
        s_c = (face.centre - self.axis_point) @ n / dn
        g = -(np.cos(theta) * (self.e1 @ n) + np.sin(theta) * (self.e2 @ n)) / dn
        return s_c + rho * g, g

    @property
    def s_bottom(self) -> float:
        return float(self.end_plane_s(self.bottom, 0.0, 0.0)[0])

    @property
    def s_top(self) -> float:
        return float(self.end_plane_s(self.top, 0.0, 0.0)[0])

    # surfaces
    def outer_radius(self, theta, s, ds: int = 0, dth: int = 0) -> np.ndarray:
        """Outer membrane radius, or a derivative of its smooth part (the shear band's step is
        left out of derivatives: they serve the thickness and the marker correction, where the
        band's sharp transition is not resolved by the targets anyway)."""
        r = _evaluate(theta, s, self.knots, self.order, self.coef, ds, dth)
        if self.band is None or ds or dth:
            return r
        cols = _band_columns(theta, s, self.R0_mm + self.t0_mm, self.band)
        return r + cols @ np.asarray(self.band_coef)

    def axial_stretch(self, theta, s) -> np.ndarray:
        """ds/dZ: axis length per unit layout height of the membrane's material."""
        dZ = _evaluate(theta, s, self.map_knots, self.map_order, self.map_coef, 1)
        return 1.0 / np.maximum(dZ, 1e-6)

    def soil_radius(self, theta, s, with_thickness: bool = False):
        """Radius of the membrane's inner surface (the soil's), and optionally the thickness.

        r_in = r_out − sec·t with t = t0 R0 / (r_in λz): r_in² − r_out r_in + sec t0 R0/λz = 0.
        """
        r = self.outer_radius(theta, s)
        r_s = self.outer_radius(theta, s, ds=1)
        r_t = self.outer_radius(theta, s, dth=1)
        sec = np.sqrt(1.0 + r_s ** 2 + (r_t / r) ** 2)
        lam_z = self.axial_stretch(theta, s) * np.sqrt(1.0 + r_s ** 2)
        q = sec * self.t0_mm * self.R0_mm / lam_z
        r_in = 0.5 * (r + np.sqrt(np.maximum(r * r - 4.0 * q, 0.0)))
        if with_thickness:
            return r_in, self.t0_mm * self.R0_mm / (r_in * lam_z)
        return r_in

    def outer_normal_curvature(self, theta, s):
        """Unit outward normals (N × 3, global) and the normal curvatures along θ and along s
        times |P_θ|² and |P_s|² (i.e. −L and −N of the second fundamental form)."""
        theta, s = np.asarray(theta, float).ravel(), np.asarray(s, float).ravel()
        r = self.outer_radius(theta, s)
        rt, rs = self.outer_radius(theta, s, dth=1), self.outer_radius(theta, s, ds=1)
        rtt, rss = self.outer_radius(theta, s, dth=2), self.outer_radius(theta, s, ds=2)
        c, sn = np.cos(theta), np.sin(theta)
        z = np.zeros_like(r)
        er, et = np.stack([c, sn, z], 1), np.stack([-sn, c, z], 1)
        ez = np.tile([0.0, 0.0, 1.0], (len(r), 1))
        P_t = rt[:, None] * er + r[:, None] * et
        P_s = rs[:, None] * er + ez
        P_tt = (rtt - r)[:, None] * er + (2 * rt)[:, None] * et
        P_ss = rss[:, None] * er
        n = np.cross(P_t, P_s)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        L, N = np.einsum("ij,ij->i", P_tt, n), np.einsum("ij,ij->i", P_ss, n)
        n_glob = n[:, :1] * self.e1 + n[:, 1:2] * self.e2 + n[:, 2:] * self.axis_dir
        return n_glob, -L, -N, np.linalg.norm(P_t, axis=1), np.linalg.norm(P_s, axis=1)


@dataclass(frozen=True)
class SurfaceResult:
    soil_volume_mm3: float
    faceted_volume_mm3: float        # the paper's faceted mesh through the target rows, fans at the ends
    axis_point: np.ndarray           # point of the axis nearest the global origin
    axis_dir: np.ndarray
    z_bottom_mm: float               # end faces along the axis from axis_point
    z_top_mm: float
    section_z_mm: np.ndarray         # along the axis from axis_point
    section_area_mm2: np.ndarray     # soil section ⟂ axis
    fit_rms_mm: float
    residuals_mm: dict[str, float]   # signed normal distance from the fitted surface (membrane),
                                     # from the fitted circle (pedestal, cap)
    warnings: tuple[str, ...]
    # grouped-jackknife standard error of the volume over the membrane points (mm³): how much the
    # volume depends on which points happen to be measured, i.e. the surface model's sampling
    # error (a band or bulge the rows do not resolve); NaN when not computed
    volume_jackknife_sigma_mm3: float = float("nan")
    volume_points_sigma_mm3: float = float("nan")   # from the points' σ (``sigma``), linearised
    fourier_order: int = 0


# ---- fitting ---------------------------------------------------------------------------------
def _ring_face(points, ring: MarkerRing, part: str, up, centres_on_surface: bool, warnings: list):
    keys = [f"marker:{i}" for i in ring.ids if f"marker:{i}" in points]
    if len(keys) < 4:
        warnings.append(f"{part} ring: {len(keys)} of {ring.count} markers measured (need ≥ 4): "
                        f"end face placed from nominal data")
        return None, {}
    P = np.array([points[k] for k in keys], float)
    centre, n, rc, rms = fit_ring(P, up)
    h = ring.marker_mm / 2
    R = rc
    if not centres_on_surface:       # chord centre at R cos(h/R) on a cylinder of radius R
        for _ in range(4):
            R = rc + R * (1.0 - np.cos(h / R))
    rel = P - centre
    radial = rel - np.outer(rel @ n, n)
    res = np.linalg.norm(radial, axis=1) - rc
    resid = {k: float(np.hypot(r, (p - centre) @ n)) * np.sign(r) for k, r, p in zip(keys, res, P)}
    shift = ring.offset_mm if part == "pedestal" else -ring.offset_mm
    face = EndFace(centre + shift * n, n, float(R), rms, len(keys), True)
    if rms > 0.2:
        warnings.append(f"{part} ring: points {rms:.3f} mm RMS from a plane circle "
                        f"(expected ≲ 0.05 mm): check the triangulation")
    return face, resid


def _cylinder_axis(P: np.ndarray):
    """Axis of the cylinder best fitting P (direction from the elongation, then Gauss–Newton)."""
    c0 = P.mean(axis=0)
    d = np.linalg.svd(P - c0)[2][0]
    d = d if d[2] >= 0 else -d
    for _ in range(10):
        e1 = np.cross(d, [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        q = P - c0
        x, y, s = q @ e1, q @ e2, q @ d
        # r² ≈ R² + 2(a x + b y) + … with a tilted axis: x - (p + α s), y - (q + β s)
        A = np.column_stack([2 * x, 2 * y, 2 * x * s, 2 * y * s, np.ones_like(x), s, s * s])
        sol = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
        c0 = c0 + sol[0] * e1 + sol[1] * e2
        d = d + sol[2] * e1 + sol[3] * e2
        d /= np.linalg.norm(d)
        if abs(sol[:4]).max() < 1e-9:
            break
    return c0, d


def fit_surface(points: dict[str, np.ndarray], layout: TargetLayout, specimen: SpecimenNominal,
                *, marker_centres: Literal["chord", "surface"] = "chord",
                use_membrane_markers: bool | None = None, fourier_order: int | None = None,
                smoothing: float = 1e-3, end_weight: float = 10.0,
                end_radius_offset_mm: float | None = None, iterations: int = 3,
                outlier_mm: float = 0.25, s_intervals: int | None = None,
                membrane_anchored: bool = True, spare_rows: int = 1,
                shear_band: tuple[np.ndarray, np.ndarray, float] | None = None,
                jackknife_folds: int = 10, sigma: dict[str, np.ndarray] | None = None,
                ) -> tuple[SurfaceModel, SurfaceResult]:
    """Fit the membrane surface to 3D target points (global mm) and integrate the soil volume.

    ``points``: "marker:<id>" (centres) / "corner:<id>" → (3,); other keys are ignored.
    ``marker_centres``: "chord" for triangulated centres (diagonals' intersection: corrected
    onto the surface), "surface" when they already are surface points.
    ``use_membrane_markers``: default True for an ArUco membrane, False for a ChArUco sheet
    (its corners are unbiased and denser; its markers only add the detector's bias).
    ``smoothing``: weight of the surface's bending energy relative to the data (dimensionless,
    per unit area). ``end_weight``: weight of the platen-radius rows. ``outlier_mm``: points
    farther than this (and than 6 robust σ) from the first fit are left out and named.
    ``s_intervals``: B-spline intervals along the axis (default: rows − 1, knots at the rows).
    ``membrane_anchored``: the membrane's layout heights 0 and H0 stay at the end faces.
    ``shear_band``: (point, unit normal, half width), global mm, of a known shear band (e.g. from
    the local strains): adds a smooth step of the soil's horizontal slip across it to the
    surface, which the targets' row spacing cannot resolve on its own (see the module notes).
    ``fourier_order``: default a quarter of the membrane's columns (≥ 4 points per shortest
    wavelength round the specimen). Half the columns (all the row can carry) made the fit nearly
    square per row: on the sheared sand 15 unresolved corners of 299 moved the volume by 0.027 %.
    ``jackknife_folds``: the membrane points are split into this many folds; the surface is
    refitted without each (a downdate of the normal equations, the other choices held) and the
    spread of those volumes gives ``volume_jackknife_sigma_mm3`` (0 or 1: not computed).
    ``sigma``: standard uncertainties (mm per global axis) of the points, keyed like ``points``:
    propagated linearly to ``volume_points_sigma_mm3`` (membrane points through the fit, ring
    points through their end face's height), treating the points as independent.
    """
    warnings: list[str] = []
    targets = membrane_targets(layout)
    R0, t0 = specimen.diameter_mm / 2, specimen.membrane_mm
    on_surface = marker_centres == "surface"
    if use_membrane_markers is None:
        use_membrane_markers = layout.membrane_style == "aruco"
    mem = [t for k, t in targets.items() if k in points
           and (t.kind == "corner" or use_membrane_markers)]
    if len(mem) < 12:
        raise ValueError(f"surface fit: {len(mem)} membrane points measured; need ≥ 12 "
                         f"(membrane style {layout.membrane_style!r})")
    P_raw = np.array([points[t.key] for t in mem], float)
    Z = np.array([t.Z for t in mem])
    half = np.array([t.half for t in mem])
    is_marker = np.array([t.kind == "marker" for t in mem])

    # axis and ends
    up0 = _cylinder_axis(P_raw)[1]
    bottom, res_b = _ring_face(points, layout.pedestal, "pedestal", up0, on_surface, warnings)
    top, res_t = _ring_face(points, layout.cap, "cap", up0, on_surface, warnings)
    if bottom is not None and top is not None:
        d = bottom.normal + top.normal
        d /= np.linalg.norm(d)
        a = 0.5 * (bottom.centre + top.centre)
    else:
        a, d = _cylinder_axis(P_raw)
    a = a - (a @ d) * d                          # the axis point nearest the global origin
    e1 = np.array([1.0, 0.0, 0.0]) - d[0] * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    frame = SurfaceModel(a, d, e1, e2, np.zeros(8), 0, np.zeros(4), np.zeros(8), 0, np.zeros(4),
                         None, None, R0, t0)  # type: ignore[arg-type]
    theta, s, rho = frame.to_frame(P_raw)
    # rows that set the knots: the chessboard corners' when there are any (ChArUco markers sit
    # between them and, uncorrected, would make the surface zig-zag by their sagitta)
    rows_s = np.unique(np.round(Z[~is_marker] if (~is_marker).sum() >= 12 else Z, 3))
    spacing = float(np.median(np.diff(rows_s))) if len(rows_s) > 1 else float(np.ptp(s))
    map_M = min(2, fourier_order or 2)
    if bottom is None:   # the global frame's origin is the nominal pedestal face centre
        bottom = EndFace(a.copy(), d.copy(), R0 + t0, float("nan"), 0, False)
    if top is None:      # where the membrane's layout reaches the nominal height
        kn = _knots(s.min(), s.max(), max(1, int(np.ptp(s) / spacing) // 3))
        c = np.linalg.lstsq(_design(theta, s, kn, map_M), Z, rcond=None)[0]
        ss = np.linspace(s.min(), s.max() + 0.5 * specimen.height_mm, 2000)
        Zs = _design(np.zeros_like(ss), ss, kn, map_M) @ c
        s_top = float(np.interp(specimen.height_mm, Zs, ss))
        top = EndFace(a + s_top * d, d.copy(), R0 + t0, float("nan"), 0, False)
        warnings.append(f"cap ring not measured: top face placed at s = {s_top:.2f} mm, where the "
                        f"membrane's layout reaches the nominal height {specimen.height_mm} mm")
    frame = _replace(frame, bottom=bottom, top=top)
    s_lo, s_hi = frame.s_bottom, frame.s_top
    if not (s.min() > s_lo - 1.0 and s.max() < s_hi + 1.0):
        warnings.append(f"membrane points span s = {s.min():.1f}…{s.max():.1f} mm beyond the end "
                        f"faces {s_lo:.1f}…{s_hi:.1f} mm: check the ring offsets")

    # basis sizes from the layout
    # knots follow the data rows: interior knots at evenly spaced fractional row indices, so
    # that no interval is empty; n_rows − 1 intervals interpolate in s (not-a-knot-like)
    row_s = np.array([np.mean(s[np.isclose(Z, z, atol=1e-3)]) for z in rows_s])
    if not np.all(np.diff(row_s) > 0):
        raise ValueError("surface fit: the membrane rows are not in order along the axis: "
                         "check the layout (ring heights, sheet orientation)")
    n_int = s_intervals or max(2, len(rows_s) - 1 - spare_rows)
    inner = np.interp(np.linspace(0, len(rows_s) - 1, n_int + 1)[1:-1], np.arange(len(rows_s)), row_s)
    knots = np.concatenate([[s_lo] * 4, inner, [s_hi] * 4])
    # columns of points round the specimen (the sheet's seam has none)
    columns = (layout.membrane_aruco.columns if layout.membrane_style == "aruco"
               else layout.membrane_charuco.squares_x - 1)
    if fourier_order is None:
        fourier_order = max(2, columns // 4)
    M = fourier_order

    # material map Z(θ, s), for ds/dZ; anchored: layout height 0 at the pedestal face and H0 at
    # the cap face (the membrane is held by the platens), which makes the membrane shell's volume
    # that of the unstretched membrane whatever the stretch distribution
    map_knots = _knots(s_lo, s_hi, max(1, int(round(n_int / 3))))
    A_map, z_map = _design(theta, s, map_knots, map_M), Z
    if membrane_anchored:
        th_a = np.arange(4 * map_M + 4) * (2 * np.pi / (4 * map_M + 4))
        w_a = np.sqrt(10.0 * len(Z) / len(th_a))
        A_map = np.vstack([A_map] + [w_a * _design(th_a, frame.end_plane_s(f, th_a, R0)[0], map_knots, map_M)
                                     for f in (bottom, top)])
        z_map = np.concatenate([Z, np.zeros_like(th_a), np.full_like(th_a, w_a * specimen.height_mm)])
    map_coef = np.linalg.lstsq(A_map, z_map, rcond=None)[0]

    # end-constraint rows and the smoothing penalty (quadrature over the surface)
    n_c = 4 * M + 4
    th_c = np.arange(n_c) * (2 * np.pi / n_c)
    off = -t0 if end_radius_offset_mm is None else end_radius_offset_mm
    xg, wg = leggauss(3)
    h_int = np.diff(knots[3:-3])
    s_q = (knots[3:-4, None] + 0.5 * h_int[:, None] * (xg + 1)).ravel()
    w_s = (0.5 * h_int[:, None] * wg).ravel()
    n_q = 2 * M + 4
    th_q = np.arange(n_q) * (2 * np.pi / n_q)
    TQ, SQ = np.meshgrid(th_q, s_q)
    wq = (np.outer(w_s, np.full(n_q, 2 * np.pi * R0 / n_q))).ravel()
    D_ss = _design(TQ, SQ, knots, M, ds=2)
    D_st = _design(TQ, SQ, knots, M, ds=1, dth=1) / R0
    D_tt = _design(TQ, SQ, knots, M, dth=2) / R0 ** 2
    area = 2 * np.pi * R0 * (s_hi - s_lo)
    lam = smoothing * len(mem) / area
    Pen = lam * (D_ss.T @ (wq[:, None] * D_ss) + 2 * D_st.T @ (wq[:, None] * D_st)
                 + D_tt.T @ (wq[:, None] * D_tt))

    keep = np.ones(len(mem), bool)
    band = None
    if shear_band is not None:      # plane (point, normal) and half width, global → s = s0 + gx x + gy y
        bp, bn, bw = np.asarray(shear_band[0], float), np.asarray(shear_band[1], float), float(shear_band[2])
        nf = np.array([bn @ e1, bn @ e2, bn @ d])
        band = ((bp - a) @ bn / nf[2], -nf[0] / nf[2], -nf[1] / nf[2], bw)
    P = P_raw.copy()
    model = None
    for it in range(max(1, iterations)):
        if model is not None and is_marker.any() and not on_surface:
            th_m, s_m = frame.to_frame(P[is_marker])[:2]
            n, kL, kN, gt, gs = model.outer_normal_curvature(th_m, s_m)
            dth = half[is_marker] / (R0 + t0)         # sheet wrapped on the unstretched outer surface
            dsz = half[is_marker] * model.axial_stretch(th_m, s_m)
            P[is_marker] = marker_centre_to_surface(P_raw[is_marker], n, dth * gt, kL / gt ** 2,
                                                    dsz * gs, kN / gs ** 2)
        theta, s, rho = frame.to_frame(P)
        A = _design(theta, s, knots, M)
        if band is not None:
            A = np.hstack([A, _band_columns(theta, s, R0 + t0, band)])
        rows_c, rhs_c = [], []
        for face in (bottom, top):
            sc, _ = frame.end_plane_s(face, th_c, R0)
            # the end circle (soil radius) in the frame, centred where the ring's axis meets it
            c_rel = face.centre - a
            ex, ey = c_rel @ e1, c_rel @ e2
            R_end = face.ring_radius_mm + off
            r_in = ex * np.cos(th_c) + ey * np.sin(th_c) + np.sqrt(
                R_end ** 2 - (ex * np.sin(th_c) - ey * np.cos(th_c)) ** 2)
            if model is None:
                r_s = np.zeros_like(th_c)
                lam_ax = _inv(_design(th_c, sc, map_knots, map_M, 1) @ map_coef)
            else:
                r_s = model.outer_radius(th_c, sc, ds=1)
                lam_ax = model.axial_stretch(th_c, sc)
            lam_z = lam_ax * np.sqrt(1 + r_s ** 2)
            t_end = t0 * R0 / (r_in * lam_z)
            C = _design(th_c, sc, knots, M)
            rows_c.append(C if band is None else np.hstack([C, np.zeros((len(C), 2))]))
            rhs_c.append(r_in + t_end * np.sqrt(1 + r_s ** 2))
        wc = np.sqrt(end_weight * keep.sum() / (len(rows_s) * n_c))   # ≈ end_weight rows of data
        Ak = A[keep]
        PenB = Pen if band is None else np.pad(Pen, ((0, 2), (0, 2)))
        lhs = Ak.T @ Ak + PenB + wc ** 2 * sum(C.T @ C for C in rows_c)
        rhs = Ak.T @ rho[keep] + wc ** 2 * sum(C.T @ r for C, r in zip(rows_c, rhs_c))
        sol = np.linalg.solve(lhs, rhs)
        coef = sol[:Pen.shape[0]]
        model = SurfaceModel(a, d, e1, e2, knots, M, coef, map_knots, map_M, map_coef,
                             bottom, top, R0, t0, band,
                             (0.0, 0.0) if band is None else tuple(map(float, sol[-2:])))
        res = rho - A @ sol
        if it == 0 and outlier_mm is not None:
            mad = 1.4826 * np.median(np.abs(res - np.median(res)))
            bad = np.abs(res) > max(outlier_mm, 6 * mad)
            if bad.any():
                keep = ~bad
                warnings.append("left out of the surface fit (off the surface by > "
                                f"{max(outlier_mm, 6 * mad):.2f} mm): "
                                + ", ".join(f"{mem[i].key} ({res[i]:+.2f} mm)" for i in np.flatnonzero(bad)))
    if model.band is not None:
        s0, gx, gy, _ = model.band
        dip = np.rad2deg(np.arctan(np.hypot(gx, gy)))
        warnings.append(f"shear band modelled: plane at s = {s0:.1f} mm on the axis, dipping "
                        f"{dip:.0f}° towards azimuth {np.rad2deg(np.arctan2(gy, gx)) % 360:.0f}°; "
                        f"horizontal slip {np.hypot(*model.band_coef):.2f} mm")
    theta, s, rho = model.to_frame(P)
    n, *_ = model.outer_normal_curvature(theta, s)
    r_fit = model.outer_radius(theta, s)
    cosn = np.einsum("ij,ij->i", n, (model.to_global(theta, s, 1.0) - model.to_global(theta, s, 0.0)))
    res = (rho - r_fit) * cosn
    resid = {t.key: float(r) for t, r in zip(mem, res)}
    fit_rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    resid.update(res_b)
    resid.update(res_t)

    vol, z_sec, a_sec = soil_volume(model)
    jk_sigma = float("nan")
    if jackknife_folds > 1:
        jk_sigma = _jackknife_volume_sigma(model, A, rho, keep, lhs, rhs, jackknife_folds)
    pts_sigma = float("nan")
    if sigma is not None:
        pts_sigma = _points_volume_sigma(model, mem, A, keep, lhs, theta, points, sigma, layout)
    faceted = faceted_volume(points, layout, model)
    if fit_rms > 0.1:
        warnings.append(f"membrane points {fit_rms:.3f} mm RMS from the fitted surface "
                        "(expected ≲ 0.03 mm): check the triangulation and the layout")
    _coverage_warnings(theta[keep], columns, warnings)
    result = SurfaceResult(vol, faceted, a, d, model.s_bottom, model.s_top, z_sec, a_sec,
                           fit_rms, resid, tuple(warnings), jk_sigma, pts_sigma, M)
    return model, result


def _volume_gradient(model: SurfaceModel, n_unknowns: int, nodes_per_interval: int = 8) -> np.ndarray:
    """∂V/∂(fit unknowns) (n_unknowns,), V = ∫∫ r_in²/2 dθ ds on soil_volume's quadrature, with
    ∂r_in/∂r_out from the thickness quadratic at fixed membrane strain (the tilted ends' wedges,
    a second-order term, left out). Unknowns: the radius coefficients, then the band's 2."""
    n_theta = max(128, 8 * model.order + 8)
    th = np.arange(n_theta) * (2 * np.pi / n_theta)
    xg, wg = leggauss(nodes_per_interval)
    edges = np.unique(np.clip(np.concatenate([[model.s_bottom], model.knots[3:-3], [model.s_top]]),
                              model.s_bottom, model.s_top))
    h = np.diff(edges)
    sq = (edges[:-1, None] + 0.5 * h[:, None] * (xg + 1)).ravel()
    ws = (0.5 * h[:, None] * wg).ravel()
    T, S = (x.ravel() for x in np.meshgrid(th, sq))
    W = np.repeat(ws, n_theta) * (2 * np.pi / n_theta)
    r = model.outer_radius(T, S)
    r_in = model.soil_radius(T, S)
    dr_in = r_in / np.maximum(2 * r_in - r, 1e-9)      # d r_in / d r_out at fixed q
    D = _design(T, S, model.knots, model.order)
    if model.band is not None:
        D = np.hstack([D, _band_columns(T, S, model.R0_mm + model.t0_mm, model.band)])
    g = (W * r_in * dr_in) @ D
    return g if len(g) == n_unknowns else np.pad(g, (0, n_unknowns - len(g)))


def _volume_sensitivities(model: SurfaceModel, A, keep, lhs) -> np.ndarray:
    """∂V/∂ρ_i (mm²) for every membrane point (0 where left out): V moves by this per mm of a
    point's radius, through the least-squares solution sol = lhs⁻¹(Aᵀρ + …)."""
    grad = _volume_gradient(model, lhs.shape[0])
    return np.where(keep, A @ np.linalg.solve(lhs, grad), 0.0)


def _points_volume_sigma(model: SurfaceModel, mem, A, keep, lhs, theta, points, sigma,
                         layout: TargetLayout) -> float:
    """σ of the volume from independent point errors: Σ (∂V/∂ρ_i σ_ρ,i)² over the membrane
    points (σ_ρ their σ along the radial direction) plus, per end face, (face area · σ of the
    face's height) with the height the mean of the ring's marker centres along the axis."""
    g = _volume_sensitivities(model, A, keep, lhs)
    er = np.cos(theta)[:, None] * model.e1 + np.sin(theta)[:, None] * model.e2
    S = np.array([sigma.get(t.key, np.full(3, np.nan)) for t in mem], float)
    s_rho = np.sqrt(((er * S) ** 2).sum(1))
    var = float(np.sum(np.where(np.isfinite(s_rho), g * s_rho, 0.0) ** 2))
    for ring, face in ((layout.pedestal, model.bottom), (layout.cap, model.top)):
        keys = [f"marker:{i}" for i in ring.ids if f"marker:{i}" in points and f"marker:{i}" in sigma]
        if not keys or not face.measured:
            continue
        s_ax = np.sqrt((((np.array([sigma[k] for k in keys]) * model.axis_dir) ** 2).sum(1)))
        area = np.pi * (face.ring_radius_mm - model.t0_mm) ** 2
        var += (area * float(np.sqrt(np.sum(s_ax ** 2))) / len(keys)) ** 2
    return float(np.sqrt(var))


def _jackknife_volume_sigma(model: SurfaceModel, A, rho, keep, lhs, rhs, folds: int) -> float:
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
    grad = _volume_gradient(model, lhs.shape[0])
    sol = np.linalg.solve(lhs, rhs)
    dv = []
    for f in range(K):
        rows = order[f::K]
        Af = A[rows]
        dv.append(grad @ (np.linalg.solve(lhs - Af.T @ Af, rhs - Af.T @ rho[rows]) - sol))
    v = np.asarray(dv)
    return float(np.sqrt((K - 1) / K * np.sum((v - v.mean()) ** 2)))


def _inv(x):
    return 1.0 / np.maximum(x, 1e-6)


def _replace(obj, **kw):
    from dataclasses import replace
    return replace(obj, **kw)


def _coverage_warnings(theta, columns: int, warnings: list) -> None:
    """Name azimuth gaps wider than 3 column spacings (the seam's one-square gap is fine)."""
    th = np.sort(np.mod(theta, 2 * np.pi))
    gaps = np.diff(np.concatenate([th, [th[0] + 2 * np.pi]]))
    limit = 3 * 2 * np.pi / columns
    if gaps.max() > limit:
        i = int(np.argmax(gaps))
        warnings.append(f"no membrane points between azimuths {np.rad2deg(th[i]):.0f}° and "
                        f"{np.rad2deg(th[i] + gaps[i]) % 360:.0f}°: the surface there is interpolated")


# ---- volume, sections, meshes ----------------------------------------------------------------
def soil_volume(model: SurfaceModel, n_theta: int | None = None, nodes_per_interval: int = 8,
                section_step_mm: float = 1.0, sections: bool = True):
    """(volume mm³, section s mm, section area mm²) of the soil between the end planes
    (sections None, None unless ``sections``)."""
    n_theta = n_theta or max(128, 8 * model.order + 8)
    th = np.arange(n_theta) * (2 * np.pi / n_theta)
    s_lo, s_hi = model.s_bottom, model.s_top
    xg, wg = leggauss(nodes_per_interval)
    edges = np.unique(np.clip(np.concatenate([[s_lo], model.knots[3:-3], [s_hi]]), s_lo, s_hi))
    h = np.diff(edges)
    sq = (edges[:-1, None] + 0.5 * h[:, None] * (xg + 1)).ravel()
    ws = (0.5 * h[:, None] * wg).ravel()

    def area(s):
        T, S = np.meshgrid(th, s)
        r = model.soil_radius(T, S)
        return np.pi * np.mean(r * r, axis=1)

    vol = float(ws @ area(sq))
    for face, sign in ((model.top, 1.0), (model.bottom, -1.0)):   # wedge of a tilted end plane
        sc, g = model.end_plane_s(face, th, 0.0)
        r = model.soil_radius(th, sc)
        vol += sign * float(np.mean(g * r ** 3 / 3) * 2 * np.pi)
    if not sections:
        return vol, None, None
    n_sec = max(2, int(np.ceil((s_hi - s_lo) / section_step_mm)) + 1)
    z_sec = np.linspace(s_lo, s_hi, n_sec)
    return vol, z_sec, area(z_sec)


def _ring_rows(points, layout: TargetLayout, model: SurfaceModel) -> list[np.ndarray]:
    """Rows of raw target points for the faceted mesh, bottom to top: the pedestal ring moved to
    its face, the membrane rows (ArUco rings / ChArUco corner rows), the cap ring moved to its face."""
    rows: list[np.ndarray] = []
    for ring, face, sign in ((layout.pedestal, model.bottom, 1.0), (layout.cap, model.top, -1.0)):
        P = np.array([points[f"marker:{i}"] for i in ring.ids if f"marker:{i}" in points])
        if face.measured and len(P) >= 3:
            rows.append(P + sign * ring.offset_mm * face.normal)
        else:
            rows.append(None)
    targets = membrane_targets(layout)
    by_row: dict[int, list] = {}
    for k, t in targets.items():
        if k in points and t.row >= 0:
            by_row.setdefault(t.row, []).append(points[k])
    mem = [np.array(by_row[r]) for r in sorted(by_row) if len(by_row[r]) >= 3]
    out = ([rows[0]] if rows[0] is not None else []) + mem + ([rows[1]] if rows[1] is not None else [])
    # sort each row by azimuth about the axis
    sorted_rows = []
    for P in out:
        th, _, _ = model.to_frame(P)
        sorted_rows.append(P[np.argsort(th)])
    return sorted_rows


def faceted_volume(points, layout: TargetLayout, model: SurfaceModel) -> float:
    """The paper's volume: a triangle mesh through the target rows, closed by fans (mm³)."""
    rows = _ring_rows(points, layout, model)
    return float(_closed_row_mesh_volume(rows, model))


def _zip_rows(n_lo: int, n_hi: int, th_lo, th_hi, o_lo: int, o_hi: int) -> list[tuple[int, int, int]]:
    """Triangles between two closed rows sorted by azimuth (indices offset by o_lo/o_hi)."""
    # start the upper row at the point nearest the lower row's first point
    j0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (th_hi - th_lo[0]))))))
    a = np.unwrap(th_lo) - th_lo[0]
    b = np.unwrap(np.roll(th_hi, -j0)) - th_lo[0]
    b = b - 2 * np.pi * np.round(b[0] / (2 * np.pi))
    a = np.append(a, a[0] + 2 * np.pi)
    b = np.append(b, b[0] + 2 * np.pi)
    tris, i, j = [], 0, 0
    while i < n_lo or j < n_hi:
        li, li1 = o_lo + i % n_lo, o_lo + (i + 1) % n_lo
        uj, uj1 = o_hi + (j + j0) % n_hi, o_hi + (j + 1 + j0) % n_hi
        if j >= n_hi or (i < n_lo and a[i + 1] <= b[j + 1]):
            tris.append((li, li1, uj))
            i += 1
        else:
            tris.append((li, uj1, uj))
            j += 1
    return tris


def _row_mesh(rows: list[np.ndarray], model: SurfaceModel):
    """Vertices and outward triangles of the closed mesh through rows (each sorted by azimuth)."""
    verts = [np.asarray(r, float) for r in rows]
    offs = np.cumsum([0] + [len(r) for r in verts])
    tris = []
    for k in range(len(verts) - 1):
        th_lo, _, _ = model.to_frame(verts[k])
        th_hi, _, _ = model.to_frame(verts[k + 1])
        tris += _zip_rows(len(verts[k]), len(verts[k + 1]), th_lo, th_hi, offs[k], offs[k + 1])
    V = np.concatenate(verts + [verts[0].mean(0, keepdims=True), verts[-1].mean(0, keepdims=True)])
    cb, ct = len(V) - 2, len(V) - 1
    nb, nt = len(verts[0]), len(verts[-1])
    tris += [(cb, offs[0] + (i + 1) % nb, offs[0] + i) for i in range(nb)]
    tris += [(ct, offs[-2] + i, offs[-2] + (i + 1) % nt) for i in range(nt)]
    return V, np.array(tris, int)


def _closed_row_mesh_volume(rows, model) -> float:
    V, F = _row_mesh(rows, model)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def soil_mesh(model: SurfaceModel, n_theta: int = 256, n_s: int | None = None):
    """A closed, watertight triangle mesh of the soil (trimesh.Trimesh, global mm).

    Rings of the soil surface between the end planes, fans at the ends. Each ring's radius is
    scaled by √(x / sin x), x = 2π/n_theta, so that its polygon has the section's area: the
    mesh volume then matches ``soil_volume`` to ~1e-5 rather than reading (2π²/3)/n² low.
    """
    import trimesh
    n_s = n_s or max(16, int(np.ceil(model.s_top - model.s_bottom)))
    th = np.arange(n_theta) * (2 * np.pi / n_theta)
    x = 2 * np.pi / n_theta
    scale = np.sqrt(x / np.sin(x))
    rows = []
    # the end rows on the (possibly tilted) end planes: one fixed-point step for s(ρ)
    s_b = model.end_plane_s(model.bottom, th, model.soil_radius(th, np.full_like(th, model.s_bottom)))[0]
    s_t = model.end_plane_s(model.top, th, model.soil_radius(th, np.full_like(th, model.s_top)))[0]
    for f in np.linspace(0.0, 1.0, n_s + 1):
        s = s_b + f * (s_t - s_b)
        rows.append(model.to_global(th, s, scale * model.soil_radius(th, s)))
    V, F = _row_mesh(rows, model)
    # the fans' centres on the end planes (the rows' means are, to O(tilt·ε))
    mesh = trimesh.Trimesh(vertices=V, faces=F, process=True)
    return mesh
