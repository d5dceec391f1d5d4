"""Soil volume and horizontal sections of a fitted surface, the paper's faceted volume, meshes.

Volume: ∫∫ r_in²/2 dθ ds between the end planes, Gauss–Legendre per knot interval in s and the
periodic trapezoid rule in θ (exact for the Fourier order), plus the wedge of an end plane that
is not perpendicular to the axis. The faceted volume is the paper's: a triangle mesh through the
target rows, closed by fans. Lengths mm, angles radians.
"""
from __future__ import annotations

import numpy as np
from numpy.polynomial.legendre import leggauss

from recon.membrane_layout import membrane_targets
from recon.surface_model import SurfaceModel
from recon.targets import TargetLayout


def volume_quadrature(model: SurfaceModel, n_theta: int | None = None, nodes_per_interval: int = 8):
    """``soil_volume``'s nodes: θ (n_theta, periodic trapezoid), and s with its weights
    (Gauss–Legendre, ``nodes_per_interval`` per knot interval between the end planes on the axis)."""
    n_theta = n_theta or max(128, 8 * model.order + 8)
    th = np.arange(n_theta) * (2 * np.pi / n_theta)
    s_lo, s_hi = model.s_bottom, model.s_top
    xg, wg = leggauss(nodes_per_interval)
    edges = np.unique(np.clip(np.concatenate([[s_lo], model.knots[3:-3], [s_hi]]), s_lo, s_hi))
    h = np.diff(edges)
    sq = (edges[:-1, None] + 0.5 * h[:, None] * (xg + 1)).ravel()
    ws = (0.5 * h[:, None] * wg).ravel()
    return th, sq, ws


def soil_volume(model: SurfaceModel, n_theta: int | None = None, nodes_per_interval: int = 8,
                section_step_mm: float = 1.0, sections: bool = True):
    """(volume mm³, section s mm, section area mm²) of the soil between the end planes
    (sections None, None unless ``sections``)."""
    th, sq, ws = volume_quadrature(model, n_theta, nodes_per_interval)
    s_lo, s_hi = model.s_bottom, model.s_top

    def area(s):
        r = model.soil_radius_grid(th, s)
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
    """The paper's volume: a triangle mesh through the target rows, closed by fans (mm³); NaN
    with fewer than two rows of ≥ 3 points (the rows are marker centres and chessboard corners:
    a marker known by its corners alone needs its centre added, as ``fit_surface`` does)."""
    rows = _ring_rows(points, layout, model)
    if len(rows) < 2:
        return float("nan")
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
