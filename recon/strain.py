"""Local membrane strains between two photo sets (issue 3, step 9).

Each membrane target has material coordinates on the unstretched membrane, from the layout:
arc length round the specimen from the seam ``X`` (mm) and height above the specimen's bottom
end face ``Z`` (mm). The targets are triangulated once in (X, Z), periodically in X so that the
ChArUco seam (or the last ArUco column) closes the ring. In each photo set every target is
expressed in cylindrical coordinates (θ, z, r) about the specimen axis, and each triangle's edges
are laid out on the locally unrolled surface: (r̄·Δθ, Δz, Δr), r̄ the triangle's mean radius.
That is exact for a cylinder (the unrolled cylinder is a plane) and keeps the meridian slope of a
bulged specimen. Per triangle, the 2×2 surface deformation gradient F maps the reference set's
unrolled edges to the current set's; the Green–Lagrange strain E = (FᵀF − I)/2 is expressed in
the reference triangle's (circumferential, vertical) frame, SPAM-style as a dict of named
quantities. Nodal values are area-weighted averages of the adjacent triangles; the grid is their
piecewise-linear interpolation over the same triangulation (NaN outside the targets' hull).

Components: ``circumferential`` = E_θθ, ``vertical`` = E_zz, ``shear`` = E_θz (tensor
component; the engineering shear angle is ≈ 2·E_θz). With ``measure="engineering"`` they are
the stretches minus one along the two directions and the change of the right angle (rad).
Compression is negative. Lengths in mm, angles in degrees unless named otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import Delaunay

from recon.targets import TargetLayout

MEASURES = ("green-lagrange", "engineering")


@dataclass(frozen=True)
class StrainField:
    theta_deg: np.ndarray        # (n_theta,) azimuth on the unstretched membrane
    z_mm: np.ndarray             # (n_z,) height on the unstretched membrane, above the bottom face
    vertical: np.ndarray         # (n_z, n_theta), NaN outside the targets' hull
    circumferential: np.ndarray
    shear: np.ndarray
    at_targets: dict[str, tuple[float, float]]   # key -> (vertical, circumferential)
    measure: str = "green-lagrange"
    radius_mm: float = float("nan")              # unstretched radius used for the arc ↔ θ map
    triangles: dict[str, np.ndarray] | None = None   # per-triangle quantities (triangle_strains)


# ---- geometry of the targets ---------------------------------------------------------------
def _stack(points: dict[str, np.ndarray], keys: list[str]) -> np.ndarray:
    return np.array([np.asarray(points[k], float).reshape(3) for k in keys])


def fit_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares cylinder through points (N, 3): (point on the axis, unit direction, radius).

    Starts from the principal axis of the cloud; the direction is returned pointing to +z."""
    pts = np.asarray(points, float)
    if len(pts) < 6:
        raise ValueError(f"fit_axis: {len(pts)} points; need ≥ 6 to fit the specimen axis")
    c0 = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c0, full_matrices=False)
    d0 = vt[0]
    d0 = d0 if d0[2] >= 0 else -d0
    e1 = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d0, e1)

    def unpack(x):
        d = d0 + x[0] * e1 + x[1] * e2
        d /= np.linalg.norm(d)
        return c0 + x[2] * e1 + x[3] * e2, d

    def residual(x):
        p, d = unpack(x)
        q = pts - p
        return np.linalg.norm(q - np.outer(q @ d, d), axis=1) - x[4]

    q = pts - c0
    r0 = float(np.mean(np.linalg.norm(q - np.outer(q @ d0, d0), axis=1)))
    sol = least_squares(residual, np.array([0.0, 0.0, 0.0, 0.0, r0]), method="lm",
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    p, d = unpack(sol.x)
    p = p + d * ((pts - p) @ d).min()   # a tidy point: the axis level of the lowest target
    return p, d, float(sol.x[4])


def cylindrical(points: np.ndarray, axis_point, axis_dir) -> np.ndarray:
    """(N, 3) points → (N, 3) columns θ (rad, right-handed about axis_dir), z along it, r."""
    d = np.asarray(axis_dir, float)
    d = d / np.linalg.norm(d)
    e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    q = np.asarray(points, float) - np.asarray(axis_point, float)
    z = q @ d
    x, y = q @ e1, q @ e2
    return np.stack([np.arctan2(y, x), z, np.hypot(x, y)], axis=1)


def material_coordinates(keys: list[str], layout: TargetLayout, radius_mm: float | None = None
                         ) -> tuple[dict[str, tuple[float, float]], float, float]:
    """Material (X arc from the seam, Z height) in mm of every recognised membrane key.

    Returns (key → (X, Z), circumference, radius). For ArUco the layout fixes azimuths but not
    the unstretched radius: pass ``radius_mm`` (needed only for marker corners and the maps)."""
    out: dict[str, tuple[float, float]] = {}
    if layout.membrane_style == "charuco":
        cs = layout.membrane_charuco
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
        ids = np.arange(cs.first_id, cs.first_id + cs.n_markers, dtype=np.int32)
        board = cv2.aruco.CharucoBoard((cs.squares_x, cs.squares_y), cs.square_mm, cs.marker_mm, d, ids)
        chess = np.array(board.getChessboardCorners(), float)[:, :2]
        quads = np.array(board.getObjPoints(), float)[:, :, :2]
        board_ids = np.array(board.getIds()).ravel()
        circumference = cs.width_mm
        z_top = cs.z_bottom_mm + cs.height_mm
        marker_quad = {int(i): quads[m] for m, i in enumerate(board_ids)}

        def xz(xy):
            return float(xy[0]), float(z_top - xy[1])
        for k in keys:
            parts = k.split(":")
            if parts[0] == "corner" and len(parts) == 2 and 0 <= int(parts[1]) < len(chess):
                out[k] = xz(chess[int(parts[1])])
            elif parts[0] == "marker" and int(parts[1]) in marker_quad:
                quad = marker_quad[int(parts[1])]
                out[k] = xz(quad.mean(axis=0) if len(parts) == 2 else quad[int(parts[2])])
        radius = circumference / (2 * np.pi)
    else:
        g = layout.membrane_aruco
        radius = float(radius_mm) if radius_mm else float("nan")
        circumference = 2 * np.pi * radius if np.isfinite(radius) else 360.0
        per_deg = circumference / 360.0
        heights = g.ring_heights_mm()
        h = g.marker_mm / 2
        offsets = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])   # OpenCV order TL, TR, BR, BL
        for k in keys:
            parts = k.split(":")
            if parts[0] != "marker" or int(parts[1]) not in g.ids:
                continue
            ring, col = divmod(int(parts[1]) - g.first_id, g.columns)
            X, Z = per_deg * 360.0 * col / g.columns, float(heights[ring])
            if len(parts) == 3:
                if not np.isfinite(radius):
                    continue
                X, Z = X + offsets[int(parts[2])][0], Z + offsets[int(parts[2])][1]
            out[k] = (float(X), float(Z))
    return out, float(circumference), float(radius)


def _simplex_edges(XZ: np.ndarray, circumference: float):
    """The Delaunay of material points replicated one circumference either side, its simplices'
    edge lengths (S, 3) and areas (S,)."""
    rep = np.concatenate([XZ + [-circumference, 0.0], XZ, XZ + [circumference, 0.0]])
    dl = Delaunay(rep)
    v = rep[dl.simplices]
    edges = np.linalg.norm(v[:, [1, 2, 0]] - v, axis=2)
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    return dl, edges, 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def target_pitch(XZ: np.ndarray, circumference: float) -> float:
    """Median Delaunay edge (mm) of material points: the spacing of a set of targets."""
    return float(np.median(_simplex_edges(XZ, circumference)[1]))


def periodic_triangulation(XZ: np.ndarray, circumference: float, max_edge_ratio: float = 3.0,
                           pitch_mm: float | None = None):
    """Delaunay triangles of material points (N, 2) on a ring of the given circumference.

    Returns (triangles (T, 3) indices, the replicated Delaunay, the replicated → original index
    map, a per-simplex 'kept' mask). Triangles with an edge longer than ``max_edge_ratio`` ×
    ``pitch_mm`` (holes, hull slivers) are dropped; the pitch defaults to the median edge, which
    is the target spacing only when the points are one per target (see ``local_strains``)."""
    n = len(XZ)
    index = np.tile(np.arange(n), 3)
    dl, edges, area = _simplex_edges(XZ, circumference)
    s = dl.simplices
    v = dl.points[s]
    pitch = float(np.median(edges)) if pitch_mm is None else float(pitch_mm)
    ok = (edges.max(axis=1) <= max_edge_ratio * pitch) & (area > 1e-9 * np.median(area) + 1e-12)
    cx = v[:, :, 0].mean(axis=1)
    main = ok & (cx >= 0.0) & (cx < circumference)
    return index[s[main]], dl, index, ok


def _locate_on_grid(tri_xy: np.ndarray, gx: np.ndarray, gz: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Triangle (index into tri_xy (M, 3, 2)) holding each node of the grid gz × gx (gx, gz
    increasing) and its barycentric coordinates: (n_z, n_x) ints (−1: none), (n_z, n_x, 3).

    Raster-style, each triangle visits only the grid nodes in its bounding box (scipy's
    find_simplex crawls erratically, up to seconds, on the co-circular Delaunay of a target grid)."""
    owner = np.full((len(gz), len(gx)), -1)
    bary = np.zeros((len(gz), len(gx), 3))
    lo, hi = tri_xy.min(axis=1), tri_xy.max(axis=1)
    i0, i1 = np.searchsorted(gx, lo[:, 0] - 1e-9), np.searchsorted(gx, hi[:, 0] + 1e-9)
    j0, j1 = np.searchsorted(gz, lo[:, 1] - 1e-9), np.searchsorted(gz, hi[:, 1] + 1e-9)
    a = tri_xy[:, 0]
    inv = np.linalg.inv(np.stack([tri_xy[:, 1] - a, tri_xy[:, 2] - a], axis=-1))
    for t in np.flatnonzero((i1 > i0) & (j1 > j0)):
        X, Z = np.meshgrid(gx[i0[t]:i1[t]], gz[j0[t]:j1[t]])
        lam = np.einsum("ij,...j->...i", inv[t], np.stack([X - a[t, 0], Z - a[t, 1]], axis=-1))
        w = np.concatenate([1 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)
        inside = w.min(axis=-1) >= -1e-9
        o = owner[j0[t]:j1[t], i0[t]:i1[t]]
        b = bary[j0[t]:j1[t], i0[t]:i1[t]]
        o[inside] = t
        b[inside] = w[inside]
    return owner, bary


def _unrolled_edges(cyl: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Edges v1 − v0, v2 − v0 of each triangle on the locally unrolled surface: (T, 2, 3)."""
    c = cyl[tri]
    dth = np.angle(np.exp(1j * (c[:, 1:, 0] - c[:, :1, 0])))
    rbar = c[:, :, 2].mean(axis=1)
    return np.stack([rbar[:, None] * dth, c[:, 1:, 1] - c[:, :1, 1], c[:, 1:, 2] - c[:, :1, 2]], axis=-1)


def _in_plane(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge coordinates (T, 2, 2) (rows: circumferential, vertical; columns: edges) in the
    triangle's frame t1 = circumferential direction in its plane, t2 = n × t1 (upwards); area."""
    n = np.cross(edges[:, 0], edges[:, 1])
    area = 0.5 * np.linalg.norm(n, axis=1)
    n = n / np.maximum(2 * area, 1e-300)[:, None]
    n = np.where(n[:, 2:3] < 0, -n, n)            # outward (+r)
    t1 = np.array([1.0, 0.0, 0.0]) - n * n[:, :1]
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    T = np.stack([t1, t2], axis=1)                # (T, 2, 3)
    return np.einsum("tij,tkj->tik", T, edges), area


def triangle_strains(ref_cyl: np.ndarray, cur_cyl: np.ndarray, tri: np.ndarray) -> dict[str, np.ndarray]:
    """Per-triangle strains from cylindrical coordinates (N, 3) of both sets.

    Returns {"F" (T,2,2), "E" (T,2,2) Green–Lagrange in the (circumferential, vertical) frame,
    "circumferential", "vertical", "shear" (E_θz), "area_change" (det F − 1), "max_shear"
    (half the difference of the principal strains), "ref_area" (mm²)}."""
    P, ref_area = _in_plane(_unrolled_edges(ref_cyl, tri))
    Q, _ = _in_plane(_unrolled_edges(cur_cyl, tri))
    F = Q @ np.linalg.inv(P)
    E = 0.5 * (np.swapaxes(F, 1, 2) @ F - np.eye(2))
    half_diff = np.sqrt(0.25 * (E[:, 0, 0] - E[:, 1, 1]) ** 2 + E[:, 0, 1] ** 2)
    return {"F": F, "E": E, "circumferential": E[:, 0, 0], "vertical": E[:, 1, 1],
            "shear": E[:, 0, 1], "area_change": np.linalg.det(F) - 1.0, "max_shear": half_diff,
            "ref_area": ref_area}


def _measure(E: np.ndarray, measure: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertical, circumferential, shear) of E (..., 2, 2) in the chosen measure."""
    if measure == "green-lagrange":
        return E[..., 1, 1], E[..., 0, 0], E[..., 0, 1]
    lam_t = np.sqrt(np.maximum(1 + 2 * E[..., 0, 0], 0.0))
    lam_z = np.sqrt(np.maximum(1 + 2 * E[..., 1, 1], 0.0))
    gamma = np.arcsin(np.clip(2 * E[..., 0, 1] / np.maximum(lam_t * lam_z, 1e-300), -1, 1))
    return lam_z - 1, lam_t - 1, gamma


# ---- the field ---------------------------------------------------------------------------
def local_strains(ref_points: dict[str, np.ndarray], cur_points: dict[str, np.ndarray],
                  layout: TargetLayout, axis_point=None, axis_dir=None, grid=(72, 48), *,
                  measure: str = "green-lagrange", marker_corners: bool | None = None,
                  radius_mm: float | None = None) -> StrainField:
    """Strain fields of the membrane from the reference set to the current set.

    ``grid`` = (n_theta, n_z). ``axis_point``/``axis_dir`` (global mm) are used for both sets;
    if not given, each set's axis is fitted to its own targets (a least-squares cylinder).
    ``marker_corners``: use "marker:<id>:<k>" keys too (default: only for the ArUco layout,
    where they are the only targets; ChArUco corners ~1.4 mm from a marker corner would make
    tiny triangles that amplify point noise). ``radius_mm``: unstretched radius for an ArUco
    layout (default: the reference set's mean radius)."""
    if measure not in MEASURES:
        raise ValueError(f"measure = {measure!r}: expected one of {', '.join(MEASURES)}")
    use_corners = (layout.membrane_style == "aruco") if marker_corners is None else marker_corners
    common = [k for k in ref_points if k in cur_points
              and (use_corners or not (k.startswith("marker:") and k.count(":") == 2))]

    def axis_of(pts):
        if axis_point is not None and axis_dir is not None:
            return np.asarray(axis_point, float), np.asarray(axis_dir, float)
        p, d, _ = fit_axis(pts)
        return p, d

    # A first pass to learn the reference radius an ArUco layout needs for its arc lengths.
    pre, _, _ = material_coordinates(common, layout, None)
    if len(pre) < 6:
        raise ValueError(f"local_strains: {len(pre)} membrane targets common to both sets "
                         f"(layout {layout.membrane_style!r}); need ≥ 6 — are the keys "
                         "'corner:<id>' / 'marker:<id>[:<k>]'?")
    p_ref, d_ref = axis_of(_stack(ref_points, list(pre)))
    if layout.membrane_style == "aruco" and radius_mm is None:
        radius_mm = float(np.mean(cylindrical(_stack(ref_points, list(pre)), p_ref, d_ref)[:, 2]))
    mat, circumference, radius = material_coordinates(common, layout, radius_mm)
    keys = list(mat)
    XZ = np.array([mat[k] for k in keys])
    ref = _stack(ref_points, keys)
    cur = _stack(cur_points, keys)
    p_cur, d_cur = axis_of(_stack(cur_points, list(pre)))
    ref_cyl, cur_cyl = cylindrical(ref, p_ref, d_ref), cylindrical(cur, p_cur, d_cur)

    # Holes are judged against the spacing of the targets, not of the points: with an ArUco
    # grid's marker corners the median edge is the marker's side, so a single marker lost where
    # the shear band cuts through it left a hole, and a row of them blanked the band itself.
    whole = np.array([k.count(":") == 1 for k in keys])
    pitch = target_pitch(XZ[whole], circumference) if 6 <= whole.sum() < len(keys) else None
    tri, dl, index, ok = periodic_triangulation(XZ, circumference, pitch_mm=pitch)
    if len(tri) == 0:
        raise ValueError("local_strains: no usable triangles between the membrane targets")
    per_tri = triangle_strains(ref_cyl, cur_cyl, tri)

    # Nodal values: area-weighted mean of the tensor over the triangles at each target.
    w = per_tri["ref_area"]
    E_sum = np.zeros((len(keys), 2, 2))
    w_sum = np.zeros(len(keys))
    for j in range(3):
        np.add.at(E_sum, tri[:, j], per_tri["E"] * w[:, None, None])
        np.add.at(w_sum, tri[:, j], w)
    with np.errstate(invalid="ignore", divide="ignore"):
        E_node = E_sum / w_sum[:, None, None]
    node_v, node_c, node_s = _measure(E_node, measure)
    at_targets = {k: (float(node_v[i]), float(node_c[i])) for i, k in enumerate(keys)}

    # Grid on the unrolled reference surface; piecewise-linear over the same triangulation.
    n_theta, n_z = int(grid[0]), int(grid[1])
    theta0 = (layout.membrane_charuco.seam_deg if layout.membrane_style == "charuco"
              else layout.membrane_aruco.theta0_deg)
    theta_deg = (np.arange(n_theta) + 0.5) * (360.0 / n_theta)
    z_mm = np.linspace(XZ[:, 1].min(), XZ[:, 1].max(), n_z)
    gX = np.mod(theta_deg - theta0, 360.0) / 360.0 * circumference
    order = np.argsort(gX)
    owner, bary = _locate_on_grid(dl.points[dl.simplices[ok]], gX[order], z_mm)
    nodes = index[dl.simplices[ok]]
    maps = []
    for node_values in (node_v, node_c, node_s):
        m = np.full((n_z, n_theta), np.nan)
        hit = owner >= 0
        vals = np.full(owner.shape, np.nan)
        vals[hit] = np.sum(bary[hit] * node_values[nodes[owner[hit]]], axis=1)
        m[:, order] = vals
        maps.append(m)
    per_tri["triangles"] = tri
    per_tri["material_XZ"] = XZ
    return StrainField(theta_deg=theta_deg, z_mm=z_mm, vertical=maps[0], circumferential=maps[1],
                       shear=maps[2], at_targets=at_targets, measure=measure, radius_mm=radius,
                       triangles=per_tri)

