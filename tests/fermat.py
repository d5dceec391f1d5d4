"""Independent projector and image measurement for checking the photo renderer.

Nothing here comes from ``tests/fakes``: the renderer traces rays forward from the camera with
vector Snell's law; this module finds the image of a known 3D point *backwards* by Fermat's
principle, so an agreement between the two is evidence rather than the code agreeing with itself.

Projection of a point P in the water: the light path P → Q_in (inner wall) → Q_out (outer wall)
→ camera centre has stationary optical length
    n_water·|P − Q_in| + n_acrylic·|Q_in − Q_out| + n_air·|Q_out − C_cam|,
with Q_in and Q_out each on its quadric x'² + y'² = A·z'² + B·z' + C (cell local frame, z' the
axis) and parameterised by azimuth φ and height z'. The minimum is found by Newton iteration on
the analytic gradient and Hessian (scipy ``trust-exact``, then polished); Q_out lies on the final
in-air ray, so the pixel is ``cv2.projectPoints(Q_out)``. A point in air is projected directly,
unless its straight line of sight crosses the cell (then it is refracted: NaN).

Image measurement. Edge positions come from pixel sums across the edge: area sampling and a
symmetric blur conserve the dark area, so the sum carries no sub-pixel-phase bias.
- ChArUco X-corners: predicted from the two diagonal markers' detected corners (a local
  homography), then refined as the crossing of the two chessboard edges through the corner,
  each fitted with a quadratic (the sheet is curved and refracted). ``cv2.cornerSubPix`` is
  offered too; on sharp synthetic images with a known answer it shows ~0.07 px median
  phase-dependent error, so it is reported, not relied on.
- Flat marker corners (in air): lines fitted to the four outer edges in undistorted normalized
  coordinates (where a flat marker's edges are straight), intersected, distorted back.
  ``CORNER_REFINE_SUBPIX`` has a ~0.2 px L-corner bias (measured in the tests).
Units: mm and pixels; pixel (0, 0) is the centre of the top-left pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize


# ----------------------------------------------------------------------------------------------
# Geometry from the truth file
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Quadric:
    """x'² + y'² = A z'² + B z' + C in the cell's local frame (mm)."""

    A: float
    B: float
    C: float

    def s(self, z):
        return self.A * z * z + self.B * z + self.C

    def radius(self, z):
        return np.sqrt(self.s(z))


@dataclass(frozen=True)
class Cell:
    origin: np.ndarray  # (3,) local origin in global mm
    R: np.ndarray  # (3, 3) local → global: X = origin + R @ x_local
    outer: Quadric
    inner: Quadric
    z_min: float
    z_max: float
    n_air: float
    n_acrylic: float
    n_water: float

    @classmethod
    def from_truth(cls, cell: dict) -> "Cell":
        return cls(
            origin=np.asarray(cell["origin"], float),
            R=np.asarray(cell["R"], float),
            outer=Quadric(*(float(cell["outer"][k]) for k in "ABC")),
            inner=Quadric(*(float(cell["inner"][k]) for k in "ABC")),
            z_min=float(cell["z_min_mm"]),
            z_max=float(cell["z_max_mm"]),
            n_air=float(cell["n_air"]),
            n_acrylic=float(cell["n_acrylic"]),
            n_water=float(cell["n_water"]),
        )

    def to_local(self, X):
        return (np.asarray(X, float) - self.origin) @ self.R

    def to_global(self, x):
        return np.asarray(x, float) @ self.R.T + self.origin


@dataclass(frozen=True)
class Camera:
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (5,) k1 k2 p1 p2 k3
    R: np.ndarray  # (3, 3) world → camera
    t: np.ndarray  # (3,)
    width: int
    height: int

    @classmethod
    def from_truth(cls, camera: dict, image: dict) -> "Camera":
        K = np.array([[camera["fx"], 0.0, camera["cx"]], [0.0, camera["fy"], camera["cy"]],
                      [0.0, 0.0, 1.0]], float)
        dist = np.array([camera[k] for k in ("k1", "k2", "p1", "p2", "k3")], float)
        return cls(K, dist, np.asarray(image["R"], float), np.asarray(image["t"], float),
                   int(camera["width"]), int(camera["height"]))

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        return cv2.Rodrigues(self.R)[0]

    def depth(self, X) -> np.ndarray:
        return (np.atleast_2d(np.asarray(X, float)) @ self.R.T + self.t)[:, 2]

    def project_straight(self, X) -> np.ndarray:
        """Pinhole + distortion, no refraction; NaN for points at or behind the camera plane."""
        X = np.atleast_2d(np.asarray(X, float))
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), self.rvec, self.t.reshape(3, 1), self.K,
                                  self.dist)
        uv = uv.reshape(-1, 2)
        uv[self.depth(X) <= 1e-9] = np.nan
        return uv


# ----------------------------------------------------------------------------------------------
# Fermat path
# ----------------------------------------------------------------------------------------------
def _surface_point(q: Quadric, phi: float, z: float, r_ref: float):
    """Point on the quadric, its first and second derivatives w.r.t. (u, z), u = r_ref·φ."""
    s = q.s(z)
    if s <= 0:
        raise ValueError(f"quadric radius² {s:.3g} ≤ 0 at z'={z:.3f} mm")
    r = np.sqrt(s)
    ds = 2 * q.A * z + q.B
    dr = ds / (2 * r)
    ddr = (2 * q.A * r - ds * dr) / (2 * s)
    c, sn = np.cos(phi), np.sin(phi)
    Q = np.array([r * c, r * sn, z])
    # Jacobian columns: d/du (= d/dφ / r_ref), d/dz
    J = np.array([[-r * sn / r_ref, dr * c], [r * c / r_ref, dr * sn], [0.0, 1.0]])
    # second derivatives: H[k] = d²Q/(dp_i dp_j) for component k
    Huu = np.array([-r * c, -r * sn, 0.0]) / r_ref**2
    Huz = np.array([-dr * sn, dr * c, 0.0]) / r_ref
    Hzz = np.array([ddr * c, ddr * sn, 0.0])
    return Q, J, (Huu, Huz, Hzz)


def _unit(v):
    d = np.linalg.norm(v)
    return v / d, d


@dataclass(frozen=True)
class FermatPath:
    P: np.ndarray  # all in the cell's local frame
    Q_in: np.ndarray
    Q_out: np.ndarray
    C: np.ndarray
    opl: float
    grad_norm: float
    last_step_mm: float
    iterations: int


def _opl_terms(x, P, Cc, cell: Cell, r_ref):
    u1, z1, u2, z2 = x
    n1, n2, n3 = cell.n_water, cell.n_acrylic, cell.n_air
    Q1, J1, H1 = _surface_point(cell.inner, u1 / r_ref, z1, r_ref)
    Q2, J2, H2 = _surface_point(cell.outer, u2 / r_ref, z2, r_ref)
    a, la = _unit(Q1 - P)
    b, lb = _unit(Q2 - Q1)
    c, lc = _unit(Cc - Q2)
    f = n1 * la + n2 * lb + n3 * lc
    g1 = n1 * a - n2 * b  # df/dQ1
    g2 = n2 * b - n3 * c  # df/dQ2
    grad = np.concatenate([J1.T @ g1, J2.T @ g2])
    # Hessian of |Q - X| w.r.t. Q is (I - e eᵀ)/|Q - X|
    I3 = np.eye(3)
    Ha = n1 * (I3 - np.outer(a, a)) / la
    Hb = n2 * (I3 - np.outer(b, b)) / lb
    Hc = n3 * (I3 - np.outer(c, c)) / lc
    H11 = J1.T @ (Ha + Hb) @ J1
    H22 = J2.T @ (Hb + Hc) @ J2
    H12 = -J1.T @ Hb @ J2
    for H, Hs, g in ((H11, H1, g1), (H22, H2, g2)):
        Huu, Huz, Hzz = Hs
        H += np.array([[g @ Huu, g @ Huz], [g @ Huz, g @ Hzz]])
    hess = np.block([[H11, H12], [H12.T, H22]])
    return f, grad, hess, Q1, Q2


def _line_quadric_t(P, d, q: Quadric):
    """Ray parameters t of P + t·d on the quadric (both real roots, sorted; empty if none)."""
    a = d[0] ** 2 + d[1] ** 2 - q.A * d[2] ** 2
    b = 2 * (P[0] * d[0] + P[1] * d[1]) - 2 * q.A * P[2] * d[2] - q.B * d[2]
    c = P[0] ** 2 + P[1] ** 2 - q.s(P[2])
    if abs(a) < 1e-300:
        return np.array([-c / b]) if b != 0 else np.array([])
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.array([])
    sq = np.sqrt(disc)
    # numerically stable pair of roots
    qq = -0.5 * (b + np.copysign(sq, b))
    roots = [qq / a] + ([c / qq] if qq != 0 else [])
    return np.sort(np.array(roots))


def _phi_z(Q):
    return np.arctan2(Q[1], Q[0]), Q[2]


def fermat_path(P_global, cam_centre_global, cell: Cell, x0=None, tol_mm: float = 1e-12,
                max_polish: int = 20) -> FermatPath:
    """Stationary optical path from a point in the water to the camera centre.

    Raises ValueError if P is not inside the inner wall, the straight line gives no start, the
    optimiser does not converge, or the path leaves the tube's axial extent.
    ``x0`` = (φ_in, z_in, φ_out, z_out) overrides the straight-line start (for tests)."""
    P = cell.to_local(P_global)
    Cc = cell.to_local(cam_centre_global)
    if P[0] ** 2 + P[1] ** 2 >= cell.inner.s(P[2]):
        raise ValueError(f"point {np.round(P_global, 3)} is not inside the cell's inner wall")
    r_ref = float(np.sqrt(cell.outer.C))
    if x0 is None:
        d = Cc - P
        t_in = [t for t in _line_quadric_t(P, d, cell.inner) if t > 0]
        t_out = [t for t in _line_quadric_t(P, d, cell.outer) if t > 0]
        if not t_in or not t_out:
            raise ValueError("straight line of sight does not cross the cell wall")
        phi1, z1 = _phi_z(P + t_in[0] * d)
        phi2, z2 = _phi_z(P + t_out[0] * d)
    else:
        phi1, z1, phi2, z2 = x0
    x = np.array([r_ref * phi1, z1, r_ref * phi2, z2], float)

    def fun(xx):
        return _opl_terms(xx, P, Cc, cell, r_ref)[0]

    def jac(xx):
        return _opl_terms(xx, P, Cc, cell, r_ref)[1]

    def hess(xx):
        return _opl_terms(xx, P, Cc, cell, r_ref)[2]

    res = minimize(fun, x, jac=jac, hess=hess, method="trust-exact",
                   options={"gtol": 1e-10, "maxiter": 200})
    x = res.x
    nit = int(res.nit)
    # Newton polish to a step below tol_mm (trust-exact stops on the gradient norm)
    step = np.inf
    for _ in range(max_polish):
        f, g, H, _, _ = _opl_terms(x, P, Cc, cell, r_ref)
        dx = np.linalg.solve(H, -g)
        step = float(np.max(np.abs(dx)))
        x = x + dx
        nit += 1
        if step < tol_mm:
            break
    f, g, H, Q1, Q2 = _opl_terms(x, P, Cc, cell, r_ref)
    if not step < 1e3 * tol_mm or np.linalg.eigvalsh(H).min() <= 0:
        raise ValueError(f"Fermat path did not converge to a minimum (last step {step:.3g} mm)")
    for name, Q in (("inner", Q1), ("outer", Q2)):
        if not cell.z_min <= Q[2] <= cell.z_max:
            raise ValueError(f"path crosses the {name} wall at z'={Q[2]:.2f} mm, outside the "
                             f"tube [{cell.z_min}, {cell.z_max}]")
    return FermatPath(P, Q1, Q2, Cc, float(f), float(np.linalg.norm(g)), step, nit)


def _normal(q: Quadric, Q):
    """Unit normal of the quadric at Q, pointing away from the axis (outward)."""
    n = np.array([2 * Q[0], 2 * Q[1], -(2 * q.A * Q[2] + q.B)])
    return n / np.linalg.norm(n)


def snell_residuals(path: FermatPath, cell: Cell) -> dict:
    """Vector Snell's law n1·(d1 × N) = n2·(d2 × N) at both interfaces (magnitude = sine law,
    direction = coplanarity), plus the on-surface residuals and the same-side (transmission) check.
    Values are dimensionless (mm for on-surface)."""
    d1 = _unit(path.Q_in - path.P)[0]
    d2 = _unit(path.Q_out - path.Q_in)[0]
    d3 = _unit(path.C - path.Q_out)[0]
    N1 = _normal(cell.inner, path.Q_in)
    N2 = _normal(cell.outer, path.Q_out)
    out = {}
    for k, (na, da, nb, db, N) in enumerate(((cell.n_water, d1, cell.n_acrylic, d2, N1),
                                             (cell.n_acrylic, d2, cell.n_air, d3, N2))):
        v = na * np.cross(da, N) - nb * np.cross(db, N)
        sin_a = np.linalg.norm(np.cross(da, N))
        sin_b = np.linalg.norm(np.cross(db, N))
        out[f"snell_vec_{k}"] = float(np.linalg.norm(v))
        out[f"sine_law_{k}"] = float(abs(na * sin_a - nb * sin_b))
        # coplanarity: incident, refracted, normal in one plane
        out[f"coplanar_{k}"] = float(abs(np.dot(np.cross(da, N), db)))
        out[f"transmits_{k}"] = bool(np.dot(da, N) > 0 and np.dot(db, N) > 0)
    out["on_inner_mm"] = float(abs(np.hypot(*path.Q_in[:2]) - cell.inner.radius(path.Q_in[2])))
    out["on_outer_mm"] = float(abs(np.hypot(*path.Q_out[:2]) - cell.outer.radius(path.Q_out[2])))
    return out


def _segment_meets_outer(P, Cc, cell: Cell, eps_mm: float = 1e-6) -> bool:
    """Does the open segment P → Cc (local frame) meet the outer wall within the tube?"""
    d = Cc - P
    L = np.linalg.norm(d)
    return any(eps_mm / L < t < 1 and cell.z_min <= P[2] + t * d[2] <= cell.z_max
               for t in _line_quadric_t(P, d, cell.outer))


def line_crosses_cell(P_global, cam_centre_global, cell: Cell, eps_mm: float = 1e-6) -> bool:
    """Does the straight line of sight from P to the camera centre cross the cell?"""
    P = cell.to_local(P_global)
    if _segment_meets_outer(P, cell.to_local(cam_centre_global), cell, eps_mm):
        return True
    # a point inside the tube is not "in air" at all
    inside = np.hypot(P[0], P[1]) < cell.outer.radius(P[2]) - eps_mm
    return bool(inside and cell.z_min <= P[2] <= cell.z_max)


def project_water(P, cam: Camera, cell: Cell) -> np.ndarray:
    """Pixel of a point in the water through the two walls; NaN if no path reaches the camera.

    Occlusion by the specimen itself is not decided here: the image decides (only detected
    targets are compared)."""
    try:
        path = fermat_path(P, cam.centre, cell)
    except ValueError:
        return np.full(2, np.nan)
    # the in-air ray must leave the wall outward and not re-enter the cell on its way
    if np.dot(_unit(path.C - path.Q_out)[0], _normal(cell.outer, path.Q_out)) <= 0:
        return np.full(2, np.nan)
    if _segment_meets_outer(path.Q_out, path.C, cell):
        return np.full(2, np.nan)
    return cam.project_straight(cell.to_global(path.Q_out))[0]  # NaN if behind the camera


def project_air(P, cam: Camera, cell: Cell) -> np.ndarray:
    """Pixel of a point in air; NaN if its line of sight crosses the cell or it is behind."""
    if line_crosses_cell(P, cam.centre, cell):
        return np.full(2, np.nan)
    return cam.project_straight(P)[0]


def project(P, medium: str, cam: Camera, cell: Cell) -> np.ndarray:
    if medium == "water":
        return project_water(P, cam, cell)
    if medium == "air":
        return project_air(P, cam, cell)
    raise ValueError(f"medium {medium!r}: expected 'water' or 'air'")


# ----------------------------------------------------------------------------------------------
# Image measurement
# ----------------------------------------------------------------------------------------------
def aruco_detector(dictionary: str = "DICT_5X5_1000",
                   refine: int = cv2.aruco.CORNER_REFINE_SUBPIX, win: int = 3):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refine
    params.cornerRefinementWinSize = win
    params.cornerRefinementMaxIterations = 100
    params.cornerRefinementMinAccuracy = 1e-4
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.ArucoDetector(d, params)


def detect_markers(img, detector) -> dict[int, np.ndarray]:
    """id → (4, 2) detected corners (OpenCV order); ids seen twice are dropped as ambiguous."""
    corners, ids, _ = detector.detectMarkers(img)
    out: dict[int, np.ndarray] = {}
    seen = set()
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel()):
        i = int(i)
        if i in seen:
            out.pop(i, None)
            continue
        seen.add(i)
        out[i] = np.asarray(c, float).reshape(4, 2)
    return out


@dataclass(frozen=True)
class CharucoGeometry:
    board: object  # cv2.aruco.CharucoBoard
    corners_mm: np.ndarray  # (Nc, 2) inner chessboard corners on the sheet, board order
    marker_ids: np.ndarray  # (Nm,)
    marker_corners_mm: dict  # id → (4, 2)
    diagonal_markers: dict  # corner id → (id_a, id_b): the two marker squares touching it
    square_mm: float
    marker_mm: float


def charuco_geometry(squares_x, squares_y, square_mm, marker_mm, first_id=0,
                     dictionary: str = "DICT_5X5_1000", legacy: bool = False) -> CharucoGeometry:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n_markers = (squares_x * squares_y) // 2
    ids = np.arange(first_id, first_id + n_markers, dtype=np.int32)
    board = cv2.aruco.CharucoBoard((int(squares_x), int(squares_y)), float(square_mm),
                                   float(marker_mm), d, ids)
    board.setLegacyPattern(bool(legacy))
    ids = np.asarray(board.getIds()).ravel()
    mc = {int(i): np.asarray(p, float).reshape(4, 3)[:, :2] for i, p in zip(ids,
                                                                       board.getObjPoints())}
    cc = np.asarray(board.getChessboardCorners(), float).reshape(-1, 3)[:, :2]
    centres = np.array([mc[int(i)].mean(0) for i in ids])
    diag = {}
    for k, c in enumerate(cc):
        dist = np.linalg.norm(centres - c, axis=1)
        near = np.nonzero(np.abs(dist - square_mm / np.sqrt(2)) < 1e-6 * square_mm)[0]
        if len(near) == 2:
            diag[k] = (int(ids[near[0]]), int(ids[near[1]]))
    return CharucoGeometry(board, cc, ids, mc, diag, float(square_mm), float(marker_mm))


@dataclass(frozen=True)
class XCornerPrediction:
    uv: np.ndarray  # (2,) predicted pixel
    scale: tuple  # (min, max) singular values of the local homography's Jacobian, px per mm
    H: np.ndarray  # (3, 3) sheet mm → pixel, local to the two diagonal markers


def _apply_h(H, pts):
    pts = np.atleast_2d(np.asarray(pts, float))
    p = np.column_stack([pts, np.ones(len(pts))]) @ H.T
    return p[:, :2] / p[:, 2:3]


def predict_xcorners(geom: CharucoGeometry, detected: dict[int, np.ndarray]):
    """Corner id → XCornerPrediction from the homography of the two diagonal markers' 8
    detected corners. Corners without both markers detected are left out. Local only: the sheet
    is curved and seen through refraction, so no global board fit."""
    out = {}
    for cid, (ia, ib) in geom.diagonal_markers.items():
        if ia not in detected or ib not in detected:
            continue
        src = np.vstack([geom.marker_corners_mm[ia], geom.marker_corners_mm[ib]])
        dst = np.vstack([detected[ia], detected[ib]])
        H, _ = cv2.findHomography(src, dst, 0)
        if H is None:
            continue
        c = geom.corners_mm[cid]
        p = H @ np.array([c[0], c[1], 1.0])
        w = p[2]
        uv = p[:2] / w
        Jh = (H[:2, :2] - np.outer(uv, H[2, :2])) / w  # d(px)/d(mm) at the corner
        sv = np.linalg.svd(Jh, compute_uv=False)
        out[cid] = XCornerPrediction(uv, (float(sv[-1]), float(sv[0])), H)
    return out


def refine_xcorner_lines(img, geom: CharucoGeometry, cid: int, pred: XCornerPrediction,
                         half_w: int | None = None, degree: int = 2, reach: float = 0.65,
                         max_rms_px: float = 0.08):
    """X-corner as the crossing of the two chessboard edges through it.

    Each edge (both halves, from a few pixels off the corner out to ``reach`` of a square) is
    sampled with the area-conserving edge locator, fitted with a polynomial of ``degree`` across
    its chord (the sheet is curved and refracted, so the edges are smooth curves; 3-MAD outliers
    dropped), and the two curves intersected. Returns the pixel, or NaN if an edge has too few
    samples or fits worse than ``max_rms_px`` (an occluded or grazing neighbourhood)."""
    img = np.asarray(img, float)
    c = geom.corners_mm[cid]
    s = geom.square_mm
    margin_px = 0.5 * (geom.square_mm - geom.marker_mm) * pred.scale[0]
    if half_w is None:
        half_w = int(np.clip(np.floor(margin_px - 1.0), 2, 5))
    p0 = pred.uv
    fits = []
    for e in (np.array([1.0, 0.0]), np.array([0.0, 1.0])):
        ends = _apply_h(pred.H, [c - s * e, c + s * e])
        chord = ends[1] - ends[0]
        t_hat = chord / np.linalg.norm(chord)
        n_hat = np.array([-t_hat[1], t_hat[0]])
        pts = []
        for sign in (-1.0, 1.0):
            a = p0
            b = _apply_h(pred.H, [c + sign * reach * s * e])[0]
            horizontal = abs((b - a)[0]) >= abs((b - a)[1])
            ax, ac = (0, 1) if horizontal else (1, 0)
            # predicted curve from the homography, sampled densely, for the window centring
            tt = np.linspace(0.0, 1.0, 64)
            curve = _apply_h(pred.H, c + sign * reach * s * e * tt[:, None])
            order = np.argsort(curve[:, ax])
            cx, cy = curve[order, ax], curve[order, ac]

            def across(st, cx=cx, cy=cy):
                return np.interp(st, cx, cy)

            # stay clear of the crossing edge (2 windows); the far end stops short of the square
            q = _edge_positions(img, a, b, None, half_w, end_margin_px=2 * half_w + 2,
                                across=across)
            if len(q):
                q = q[np.linalg.norm(q - a, axis=1) >= 2 * half_w + 2]
            if len(q) >= 3:
                pts.append(q)
        if len(pts) < 2:
            return np.full(2, np.nan)
        q = np.vstack(pts) - p0
        tq, nq = q @ t_hat, q @ n_hat
        keep = np.ones(len(tq), bool)
        for _ in range(3):
            coef = np.polyfit(tq[keep], nq[keep], degree)
            r = nq - np.polyval(coef, tq)
            mad = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
            new_keep = np.abs(r) <= max(3.0 * mad, 0.02)
            if np.array_equal(new_keep, keep) or new_keep.sum() < degree + 4:
                break
            keep = new_keep
        rms = float(np.sqrt(np.mean(r[keep] ** 2)))
        if rms > max_rms_px or keep.sum() < max(8, 0.7 * len(keep)):
            return np.full(2, np.nan)
        fits.append((t_hat, n_hat, coef))
    # intersect n_i(x) = poly_i(t_i(x)), x = p - p0, by Newton iteration from p0
    x = np.zeros(2)
    for _ in range(20):
        F, J = [], []
        for t_hat, n_hat, coef in fits:
            t = x @ t_hat
            F.append(x @ n_hat - np.polyval(coef, t))
            J.append(n_hat - np.polyval(np.polyder(coef), t) * t_hat)
        dx = np.linalg.solve(np.array(J), -np.array(F))
        x = x + dx
        if np.max(np.abs(dx)) < 1e-9:
            break
    return p0 + x


def refine_xcorners(img, pts, half_win: int = 3):
    """cv2.cornerSubPix on an X-corner (saddle): unbiased for a symmetric corner."""
    pts = np.asarray(pts, np.float32).reshape(-1, 1, 2).copy()
    if len(pts) == 0:
        return np.zeros((0, 2))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-5)
    g = img if img.dtype == np.uint8 else np.clip(img, 0, 255).astype(np.uint8)
    out = cv2.cornerSubPix(g, pts, (half_win, half_win), (-1, -1), crit)
    return out.reshape(-1, 2).astype(float)


def undistort_px(uv, K, dist):
    """Distorted pixels → normalized ideal coordinates, iterated to convergence and polished
    with Newton steps on cv2.projectPoints so that the round trip is exact to ~1e-9 px."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, criteria=crit).reshape(-1, 2)
    for _ in range(3):
        uv_hat, jac = _distort(xy, K, dist, want_jac=True)
        r = uv - uv_hat
        if np.max(np.abs(r)) < 1e-10:
            break
        xy += np.linalg.solve(jac, r[:, :, None])[:, :, 0]
    return xy


def _distort(xy, K, dist, want_jac=False):
    """Normalized ideal → distorted pixels (cv2.projectPoints of (x, y, 1)); optional 2×2 d/dxy."""
    X = np.column_stack([xy, np.ones(len(xy))])
    uv, J = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    uv = uv.reshape(-1, 2)
    if not want_jac:
        return uv
    # d uv / d tvec equals d uv / d X for R = I; at Z = 1, d/dx = d/dtx
    Jt = J[:, 3:6].reshape(-1, 2, 3)[:, :, :2]
    return uv, Jt


def _edge_positions(img, a, b, inside, half_w, end_margin_px, across=None):
    """Sub-pixel points on the dark/light edge from a to b (pixels).

    For each pixel row (near-vertical edge) or column (near-horizontal edge) crossing the edge,
    the edge position is recovered from the sum of the normalised intensities over a window
    across it: with area sampling (or any symmetric blur) the dark area in the window equals the
    distance from the window's dark end to the edge, whatever the edge's sub-pixel phase.
    ``inside`` is the sign (along the across axis) of the dark side, or None to take it from the
    profiles. ``across(s)`` predicts the across coordinate at step s (default: the chord a–b).
    The dark and light levels are the window ends, fitted with a linear trend along the edge."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    d = b - a
    horizontal = abs(d[0]) >= abs(d[1])
    ax = 0 if horizontal else 1  # coordinate stepped along the edge
    ac = 1 - ax  # coordinate across it
    lo, hi = sorted((a[ax], b[ax]))
    m = max(end_margin_px * abs(d[ax]) / np.linalg.norm(d), 0.0)
    steps = np.arange(int(np.ceil(lo + m)), int(np.floor(hi - m)) + 1)
    if len(steps) < 3:
        return np.zeros((0, 2))
    if across is None:
        def across(st):
            return a[ac] + (st - a[ax]) * d[ac] / d[ax]
    H, W = img.shape
    n_ac, n_ax = (H, W) if ac == 1 else (W, H)
    centre = {int(st): float(across(st)) for st in steps}
    for _ in range(3):  # re-centre the windows on the measured edge
        prof, pos0 = [], []
        for st, c0 in centre.items():
            ci = int(round(c0))
            idx = np.arange(ci - half_w, ci + half_w + 1)
            if idx[0] < 0 or idx[-1] >= n_ac or st < 0 or st >= n_ax:
                continue
            v = img[idx, st] if ac == 1 else img[st, idx]
            prof.append(v.astype(float))
            pos0.append((st, idx[0]))
        if len(prof) < 3:
            return np.zeros((0, 2))
        prof = np.array(prof)
        pos0 = np.array(pos0, float)
        side = inside
        if side is None:
            side = 1.0 if np.median(prof[:, -1] - prof[:, 0]) < 0 else -1.0
        dark_low = side < 0  # dark side at the low-index end of the window
        k = int(np.clip(half_w - 2, 1, 3))  # end pixels averaged for the levels, on plateau
        dark_end = (prof[:, :k] if dark_low else prof[:, -k:]).mean(1)
        light_end = (prof[:, -k:] if dark_low else prof[:, :k]).mean(1)
        st = pos0[:, 0]
        D = np.polyval(np.polyfit(st, dark_end, 1), st) if len(st) > 3 else np.median(dark_end)
        Lv = np.polyval(np.polyfit(st, light_end, 1), st) if len(st) > 3 else np.median(light_end)
        D = np.broadcast_to(D, st.shape)
        Lv = np.broadcast_to(Lv, st.shape)
        ok = (Lv - D) > 0.3 * np.median(Lv - D)
        f_dark = np.clip((Lv[:, None] - prof) / (Lv - D)[:, None], -0.5, 1.5)
        n = prof.shape[1]
        sums = f_dark.sum(1)
        e = (pos0[:, 1] - 0.5 + sums) if dark_low else (pos0[:, 1] + n - 0.5 - sums)
        new_centre = {int(k): float(v) for k, v in zip(st, e)}
        moved = any(int(round(new_centre[k])) != int(round(centre[k])) for k in new_centre)
        centre = new_centre
        if not moved:
            break
    pts = np.column_stack([st, e]) if ax == 0 else np.column_stack([e, st])
    return pts[ok]


def refine_marker_lines(img, corners, K, dist, half_w: int | None = None):
    """Marker corners from straight lines fitted to its four outer edges, intersected.

    The lines are fitted in undistorted normalized coordinates (a flat marker's edges are
    straight there) and the intersections distorted back to pixels. Returns (4, 2), NaN rows
    where an edge had too few samples."""
    c = np.asarray(corners, float).reshape(4, 2)
    img = np.asarray(img, float)
    sides = [np.linalg.norm(c[k] - c[(k + 1) % 4]) for k in range(4)]
    centre = c.mean(0)
    lines = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        hw = half_w
        if hw is None:
            # the black ring across this edge is 1/7 of the marker's extent across it (5×5 bits
            # plus a one-bit border): the window must stay inside it and the white margin
            ring = min(sides[(k - 1) % 4], sides[(k + 1) % 4]) / 7.0
            hw = int(np.clip(np.floor(0.75 * ring), 2, 5))
        d = b - a
        horizontal = abs(d[0]) >= abs(d[1])
        ac = 1 if horizontal else 0
        c_edge = a[ac] + (centre[1 - ac] - a[1 - ac]) * d[ac] / d[1 - ac]
        inside = np.sign(centre[ac] - c_edge)  # marker is dark, outside light
        pts = _edge_positions(img, a, b, inside, hw, end_margin_px=hw + 2)
        if len(pts) < 3:
            lines.append(None)
            continue
        xy = undistort_px(pts, K, dist)
        mu = xy.mean(0)
        _, _, vt = np.linalg.svd(xy - mu)
        nrm = vt[1]
        lines.append((nrm, nrm @ mu))
    out = np.full((4, 2), np.nan)
    for k in range(4):
        l1, l2 = lines[(k - 1) % 4], lines[k]  # corner k joins edge k-1 and edge k
        if l1 is None or l2 is None:
            continue
        A = np.array([l1[0], l2[0]])
        xy = np.linalg.solve(A, np.array([l1[1], l2[1]]))
        out[k] = _distort(xy[None], K, dist)[0]
    return out


def diagonal_centre(corners):
    """Intersection of the diagonals 0–2 and 1–3 of a detected quadrilateral."""
    c = np.asarray(corners, float).reshape(4, 2)
    d1, d2 = c[2] - c[0], c[3] - c[1]
    A = np.column_stack([d1, -d2])
    s, _ = np.linalg.solve(A, c[1] - c[0])
    return c[0] + s * d1


def stats(err) -> dict:
    e = np.asarray(err, float)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {"n": 0, "median": np.nan, "p95": np.nan, "max": np.nan}
    return {"n": int(len(e)), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "max": float(e.max()), "mean": float(e.mean())}
