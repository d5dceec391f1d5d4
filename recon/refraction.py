"""Rays through the cell's two walls (paper Eq. 14–26), and the forward model back out.

Backward (image → water): from a camera centre along an in-air ray, meet the outer wall (the
nearest positive root of the ray–quadric quadratic), refract into the acrylic, meet the inner
wall, refract into the water. Vector Snell (Eq. 43): with unit incident i, unit normal n on the
incident side (i·n < 0) and η = n1/n2,
    r = η i − (η (i·n) + sqrt(1 − η² (1 − (i·n)²))) n,
a negative root being total internal reflection (flagged, not traced).

Forward (water point → in-air ray): the in-air direction from the camera centre whose backward
trace passes through the point. Solved per observation by Newton iteration on the two tangent
coordinates of the direction (finite-difference 2×2 Jacobian, all observations at once), from
the straight line of sight; the implicit-function theorem then gives the direction's derivative
with respect to the point, which the triangulation's Gauss–Newton uses.

Everything is vectorised over N rays; arrays are global mm unless named _local.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from recon.camera import CameraModel, Pose
from recon.cell import CellQuadric, WallSurface
from recon.refraction_kernels import newton_rays
from recon.rig import CellNominal


class RefractiveIndices(NamedTuple):
    n_air: float = 1.000277
    n_acrylic: float = 1.491
    n_water: float = 1.333

    @staticmethod
    def from_nominal(nominal: CellNominal) -> "RefractiveIndices":
        return RefractiveIndices(nominal.n_air, nominal.n_acrylic, nominal.n_water)


# ----------------------------------------------------------------------------------------------
# Primitives. Internally vectors are (3, N) arrays (component first, contiguous rows: several
# times faster than (N, 3) column access); the public wrappers take and return (N, 3).
# ----------------------------------------------------------------------------------------------
def _intersect_T(o, d, wall: WallSurface, t_min: float):
    A, B, C = wall.A, wall.B, wall.C
    a = d[0] * d[0] + d[1] * d[1] - A * d[2] * d[2]
    b = 2 * (o[0] * d[0] + o[1] * d[1]) - (2 * A * o[2] + B) * d[2]
    c = o[0] * o[0] + o[1] * o[1] - (A * o[2] + B) * o[2] - C
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -0.5 * (b + np.copysign(np.sqrt(disc), b))  # numerically stable pair: q/a and c/q
        t1, t2 = q / a, c / q
        lin = np.abs(a) < 1e-14  # (unit d) ray along a generator: the equation is linear
        if lin.any():
            t1 = np.where(lin, -c / b, t1)
            t2 = np.where(lin, np.nan, t2)
        t1 = np.where(t1 > t_min, t1, np.inf)
        t2 = np.where(t2 > t_min, t2, np.inf)
    t = np.minimum(t1, t2)
    hit = (disc >= 0) & np.isfinite(t)
    return np.where(hit, t, np.nan), hit


def _normal_T(x, wall: WallSurface):
    n = np.stack([2 * x[0], 2 * x[1], -(2 * wall.A * x[2] + wall.B)])
    return n / np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])


def _refract_T(i, n, eta):
    cos_i = -(i[0] * n[0] + i[1] * n[1] + i[2] * n[2])
    sgn = np.where(cos_i < 0, -1.0, 1.0)  # orient n so that i·n < 0
    cos_i = np.abs(cos_i)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    ok = k >= 0
    with np.errstate(invalid="ignore"):
        r = eta * i + (sgn * (eta * cos_i - np.sqrt(k))) * n
    r = r / np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    return r, ok


def intersect_wall(o: np.ndarray, d: np.ndarray, wall: WallSurface, t_min: float = 1e-9):
    """Nearest ray parameter t > t_min of o + t d (unit d) on the wall (local frame, (N, 3)).

    Returns (t (N,), hit (N,) bool); t is NaN where the ray misses."""
    return _intersect_T(np.asarray(o, float).T, np.asarray(d, float).T, wall, t_min)


def wall_normal(x_local: np.ndarray, wall: WallSurface) -> np.ndarray:
    """Unit outward (away from the axis) normals of the wall at local points (N, 3)."""
    return _normal_T(np.asarray(x_local, float).T, wall).T


def refract(i: np.ndarray, n: np.ndarray, eta) -> tuple[np.ndarray, np.ndarray]:
    """Vector Snell's law for unit incident directions i and unit normals n (N, 3); n is flipped
    where needed so that i·n < 0. Returns (unit refracted directions, ok); ok is False on total
    internal reflection (direction NaN)."""
    r, ok = _refract_T(np.asarray(i, float).T, np.asarray(n, float).T, eta)
    return r.T, ok


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _unit_T(v):
    return v / np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _dot_T(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _in_range_T(cell: CellQuadric, x):
    if cell.z_range_mm is None:
        return np.ones(x.shape[1], bool)
    z = cell.R[2] @ x + cell.centre[2]  # global height
    return (z >= cell.z_range_mm[0]) & (z <= cell.z_range_mm[1])


class WallTrace(NamedTuple):
    """A backward trace (local frame, (3, N)): outer hit, inner hit, directions in the acrylic
    and in the water; valid and reason (N,)."""

    outer: np.ndarray
    inner: np.ndarray
    dir_acrylic: np.ndarray
    dir_water: np.ndarray
    valid: np.ndarray
    reason: np.ndarray  # 0 ok, 1 misses the outer wall, 2 TIR there, 3 misses inner, 4 TIR there


def _trace_T(o, d, cell: CellQuadric, ns) -> WallTrace:
    n_air, n_acr, n_w = ns
    outer, inner = cell.outer(), cell.inner()
    t1, hit1 = _intersect_T(o, d, outer, 0.0)
    hit1 &= o[0] * o[0] + o[1] * o[1] > outer.s(o[2])  # the ray starts outside the wall
    q1 = o + t1 * d
    hit1 &= _in_range_T(cell, q1)
    d2, ok1 = _refract_T(d, _normal_T(q1, outer), n_air / n_acr)
    t2, hit2 = _intersect_T(q1, d2, inner, 0.0)
    q2 = q1 + t2 * d2
    hit2 &= _in_range_T(cell, q2)
    w, ok2 = _refract_T(d2, _normal_T(q2, inner), n_acr / n_w)
    reason = np.select([~hit1, ~ok1, ~hit2, ~ok2], [1, 2, 3, 4], 0)
    return WallTrace(q1, q2, d2, w, reason == 0, reason)


# ----------------------------------------------------------------------------------------------
# Backward: image rays into the water
# ----------------------------------------------------------------------------------------------
def trace_into_water(origins: np.ndarray, dirs: np.ndarray, cell: CellQuadric, n_air: float,
                     n_acrylic: float, n_water: float):
    """In-air rays (origins (N, 3) or (3,) outside the cell, directions (N, 3), global mm)
    through both walls. Returns (points on the inner wall (N, 3), unit directions in the water
    (N, 3), valid (N,)); invalid rays (missing a wall, crossing it beyond the tube's height range,
    or totally internally reflected) have NaN rows."""
    d = np.atleast_2d(np.asarray(dirs, float))
    o = np.broadcast_to(np.asarray(origins, float), d.shape)
    oT = cell.R.T @ (o - cell.centre).T
    dT = _unit_T(cell.R.T @ d.T)
    tr = _trace_T(oT, dT, cell, (n_air, n_acrylic, n_water))
    p = np.where(tr.valid[:, None], (cell.R @ tr.inner).T + cell.centre, np.nan)
    w = np.where(tr.valid[:, None], (cell.R @ tr.dir_water).T, np.nan)
    return p, w, tr.valid


def pixel_rays(camera: CameraModel, pose: Pose, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) → (camera centre (3,), unit in-air directions (N, 3)) in global mm."""
    uv = np.atleast_2d(np.asarray(uv, float))
    x, y = camera.pixel_to_normalized(uv[:, 0], uv[:, 1])
    d = np.column_stack([x, y, np.ones_like(x)]) @ pose.R  # camera → world
    return pose.centre, _unit(d)


def sighting_rays(camera: CameraModel, poses, image_index: np.ndarray, uv: np.ndarray):
    """``pixel_rays`` of many images at once: sightings ``uv`` (M, 2) in images ``image_index``
    (M,) of ``poses`` → (camera centres (M, 3), unit in-air directions (M, 3)), global mm."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    img = np.asarray(image_index, int)
    if not len(img):
        return np.zeros((0, 3)), np.zeros((0, 3))
    used = np.unique(img)
    R = np.zeros((len(poses), 3, 3))
    C = np.zeros((len(poses), 3))
    R[used] = [poses[i].R for i in used]
    C[used] = [poses[i].centre for i in used]
    x, y = camera.pixel_to_normalized(uv[:, 0], uv[:, 1])
    d = np.einsum("mj,mjk->mk", np.column_stack([x, y, np.ones_like(x)]), R[img])  # camera → world
    return C[img], _unit(d)


# ----------------------------------------------------------------------------------------------
# Forward: water points → in-air rays
# ----------------------------------------------------------------------------------------------
class CellProjection(NamedTuple):
    dirs_air: np.ndarray       # (N, 3) unit in-air directions from the camera centre (global)
    outer_points: np.ndarray   # (N, 3) where the ray meets the outer wall (global)
    inner_points: np.ndarray   # (N, 3) where it meets the inner wall (global)
    miss_mm: np.ndarray        # (N,) distance of the point from the traced water ray
    valid: np.ndarray          # (N,) converged, transmitted, point ahead of the water ray
    ddir_dpoint: np.ndarray | None  # (N, 3, 3) d(dirs_air)/d(point), if asked for


def _tangent_basis_T(d):
    """Two unit vectors orthogonal to each unit d (3, N) and to each other."""
    use_z = np.abs(d[2]) < 0.9
    helper = np.where(use_z, np.array([[0.0], [0.0], [1.0]]), np.array([[1.0], [0.0], [0.0]]))
    e1 = _unit_T(np.cross(d, helper, axis=0))
    return e1, np.cross(d, e1, axis=0)


def project_through_cell(points_in_water: np.ndarray, camera_centre: np.ndarray,
                         cell: CellQuadric, ns, dirs0: np.ndarray | None = None,
                         tol_mm: float = 1e-9, max_iterations: int = 30,
                         with_jacobian: bool = False) -> CellProjection:
    """The in-air ray from each camera centre ((3,) or (N, 3)) to each water point (N, 3) that
    refracts through both walls onto the point (mm). ``ns`` = (n_air, n_acrylic, n_water).
    ``dirs0`` (N, 3) warm-starts the in-air directions (default: the straight line of sight).
    Occlusion by the specimen is not decided here.

    The pixel is then the camera's projection of ``outer_points`` (see ``project_points``)."""
    Pg = np.atleast_2d(np.asarray(points_in_water, float))
    N = len(Pg)
    P = cell.R.T @ (Pg - cell.centre).T                      # (3, N) local
    Cc = cell.R.T @ (np.broadcast_to(np.asarray(camera_centre, float), (N, 3)) - cell.centre).T
    d0 = _unit_T(P - Cc) if dirs0 is None else _unit_T(cell.R.T @ np.asarray(dirs0, float).T)
    e1, e2 = _tangent_basis_T(d0)
    inside = P[0] * P[0] + P[1] * P[1] < cell.inner().s(P[2])

    # per sighting, compiled: Newton on the miss with a forward-difference Jacobian (step 1e-7)
    # kept until the direction has moved 1e-5 rad (chord Newton: one trace per iteration instead
    # of three), backtracking, and the Jacobian at the solution (recon.refraction_kernels)
    outer_w, inner_w = cell.outer(), cell.inner()
    zr = cell.z_range_mm
    walls = np.array([outer_w.A, outer_w.B, outer_w.C, inner_w.A, inner_w.B, inner_w.C,
                      *cell.R[2], cell.centre[2], 0.0 if zr is None else 1.0,
                      *(zr if zr is not None else (0.0, 0.0)), *ns], float)
    uv, g, outer_l, inner_l, water_l, valid, Jm = newton_rays(
        *(np.ascontiguousarray(a) for a in (P, Cc, d0, e1, e2)), inside, walls, float(tol_mm),
        int(max_iterations), 1e-7, 1e-5, bool(with_jacobian))
    tr = WallTrace(outer_l, inner_l, None, water_l, valid, None)
    d_un = d0 + uv[0] * e1 + uv[1] * e2
    d_local = _unit_T(d_un)
    miss = np.hypot(*g)
    ddir = None
    if with_jacobian:
        # implicit function: g(uv, P) = Eᵀ (I − w wᵀ)(P − Q_in) = 0 ⇒ duv/dP = −J⁻¹ Eᵀ (I − w wᵀ)
        a, b, c, d = np.where(valid, Jm, np.array([[1.0], [0.0], [0.0], [1.0]]))
        det = a * d - b * c
        Jinv = ((d / det, -b / det), (-c / det, a / det))
        w = tr.dir_water
        E = (e1, e2)
        EPw = [E[k] - _dot_T(E[k], w) * w for k in range(2)]   # rows of Eᵀ(I − w wᵀ), (3, N)
        duv = [-(Jinv[i][0] * EPw[0] + Jinv[i][1] * EPw[1]) for i in range(2)]
        dun = e1[:, None] * duv[0][None] + e2[:, None] * duv[1][None]  # d(d_un)/dP, (3, 3, N)
        # d(unit d)/dP = (I − d dᵀ)/|d_un| · d(d_un)/dP
        norm = np.sqrt(_dot_T(d_un, d_un))
        dl = (dun - d_local[:, None] * _dot_T(d_local, dun)[None]) / norm
        # local → global on both sides: R · dl · Rᵀ
        Rm = cell.R
        tmp = np.tensordot(Rm, dl, axes=(1, 0))                          # (3, 3, N)
        ddir = np.tensordot(tmp, Rm, axes=(1, 1)).transpose(1, 0, 2)      # (N, 3, 3)
        ddir[~valid] = np.nan
    nan = ~valid[:, None]
    return CellProjection(np.where(nan, np.nan, (cell.R @ d_local).T),
                          np.where(nan, np.nan, (cell.R @ tr.outer).T + cell.centre),
                          np.where(nan, np.nan, (cell.R @ tr.inner).T + cell.centre),
                          np.where(valid, miss, np.nan), valid, ddir)


def project_points(points_in_water: np.ndarray, camera: CameraModel, pose: Pose,
                   cell: CellQuadric, ns) -> np.ndarray:
    """Pixels (N, 2) of water points seen through the cell by one camera; NaN where no
    refracted path reaches the camera."""
    res = project_through_cell(points_in_water, pose.centre, cell, ns)
    return pose.project(camera, res.outer_points)
