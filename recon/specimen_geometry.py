"""Small geometry of the specimen from target points (global mm): marker centres moved onto the
surface, the end faces from the platen rings, the axis of a roughly cylindrical point set.

Marker centres (the intersection of the imaged corners' diagonals) lie on the corners' chord
plane, a sagitta ½(κ_w a² + κ_h b²) inside a curved surface (~0.13 mm for a 6 mm marker on a
36 mm radius): ``marker_centre_to_surface`` moves them out along the normal; the surface fit
(``recon.surface``) iterates it with the fitted surface's curvature, for an ArUco membrane and
for the platen rings.

A marker measured at its four corners gets its centre from them (``centres_from_corners``): for
the end rings and the faceted mesh. The surface fit then uses the corners, not that centre: it
adds no data, and its sagitta correction, taken from the fitted surface's curvature between its
own corners, would be set by the centre itself (a loop of gain −1: the steel cylinder read
−0.086 %, a ChArUco sheet with its markers −0.30 %, from exact points).

Ends: the pedestal's and cap's marker rings give each end face (``ring_face``: plane fitted to
the ring's centres, its normal, shifted by the layout's offset) and its radius.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.targets import MarkerRing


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


def centres_from_corners(points: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``marker:<id>`` = the mean of its four corners ``marker:<id>:<k>`` (the corners' chord
    plane's centre, as the diagonals' intersection is for a symmetric quad), for every marker
    whose four corners are in ``points`` and whose centre is not."""
    groups: dict[str, int] = {}
    for key in points:
        if key.startswith("marker:") and key.count(":") == 2:
            base = key.rsplit(":", 1)[0]
            groups[base] = groups.get(base, 0) + 1
    return {base: np.mean([points[f"{base}:{k}"] for k in range(4)], axis=0)
            for base, n in groups.items()
            if base not in points and all(f"{base}:{k}" in points for k in range(4))}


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


def ring_face(points, ring: MarkerRing, part: str, up, centres_on_surface: bool, warnings: list):
    """The end face of the ``part`` ("pedestal" or "cap") from its ring's measured marker centres
    and each marker's signed distance from the fitted circle; (None, {}) and a warning with fewer
    than 4 markers. ``centres_on_surface`` False: the centres are chord centres (see the notes)."""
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


def cylinder_axis(P: np.ndarray):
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
