"""Truth for a rendered photo set.

``truth.json`` beside the images holds the true camera, poses, cell, 3D target points and soil
volume (format "photosoil-truth/1"). It is for tests and benchmarks only: nothing in the
product may read it. Target keys are ``marker:<id>`` (centre and 4 corners in OpenCV's
detectMarkers order) and ``corner:<id>`` (ChArUco inner chessboard corners).
"""
from __future__ import annotations

import numpy as np

from tests.fakes.textures import charuco_layout

FORMAT = "photosoil-truth/1"


def target_truth(world) -> dict:
    """Every target's true 3D geometry (global mm) at the world's present state."""
    spec = world.specimen_geometry()
    L = world.layout
    r_ref = spec.R0 + spec.t0
    out: dict[str, dict] = {}

    def marker(key_id, group, medium, centre, corners):
        out[f"marker:{key_id}"] = {"group": group, "medium": medium,
                                   "centre": np.asarray(centre).tolist(),
                                   "corners": np.asarray(corners).tolist()}

    if L.membrane_style == "aruco":
        g = L.membrane_aruco
        h = g.marker_mm / 2
        for r, Z in enumerate(g.ring_heights_mm()):
            for c in range(g.columns):
                th = np.deg2rad(g.theta0_deg) + 2 * np.pi * c / g.columns
                dt = h / r_ref
                corners = spec.membrane_point(np.array([th - dt, th + dt, th + dt, th - dt]),
                                              np.array([Z + h, Z + h, Z - h, Z - h]))
                marker(g.first_id + r * g.columns + c, "membrane", "water",
                       spec.membrane_point(th, Z), corners)
    else:
        cs = L.membrane_charuco
        board, board_ids, obj, chess, _ = charuco_layout(cs.squares_x, cs.squares_y, cs.square_mm,
                                                         cs.marker_mm, L.dictionary, cs.first_id)
        z_top = cs.z_bottom_mm + cs.height_mm

        def sheet(xy):
            xy = np.asarray(xy, float)
            return spec.membrane_point(np.deg2rad(cs.seam_deg) + xy[..., 0] / r_ref, z_top - xy[..., 1])

        for m, quad in enumerate(obj):
            marker(int(board_ids[m]), "membrane", "water", sheet(quad.mean(axis=0)), sheet(quad))
        pts = sheet(chess)
        for i, p in enumerate(pts):
            out[f"corner:{i}"] = {"group": "membrane", "medium": "water", "point": p.tolist()}

    for part, ring in (("pedestal", L.pedestal), ("cap", L.cap)):
        radius = spec.pedestal_radius if part == "pedestal" else spec.cap_radius
        h = ring.marker_mm / 2
        sign = -1.0 if part == "pedestal" else 1.0   # rigid_point's z_rel: below / above the face
        for k, i in enumerate(ring.ids):
            th = np.deg2rad(ring.theta0_deg) + 2 * np.pi * k / ring.count
            dt = h / radius
            z = ring.offset_mm
            zs = np.array([z + sign * h, z + sign * h, z - sign * h, z - sign * h])
            corners = spec.rigid_point(part, np.array([th - dt, th + dt, th + dt, th - dt]), zs)
            marker(i, part, "water", spec.rigid_point(part, th, z), corners)

    cell = world.cell_geometry()
    R_out = np.sqrt(cell.outer.C)
    mid = world.config.cell.mid_z_mm
    h = L.cell.marker_mm / 2
    for i, theta_deg, z in L.cell.positions():
        th = np.deg2rad(theta_deg)
        zl = z - mid
        dt = h / R_out
        ths = np.array([th, th - dt, th + dt, th + dt, th - dt])
        zz = np.array([zl, zl + h, zl + h, zl - h, zl - h])
        r = cell.outer.radius(zz)
        pts = cell.to_global(np.stack([r * np.cos(ths), r * np.sin(ths), zz], axis=-1))
        marker(i, "cell", "air", pts[0], pts[1:])

    for i, m in L.control_markers().items():
        marker(i, "control", "air", m["centre"], m["corners"])
    return out


def photo_set_truth(world, images: list[dict], scale: float) -> dict:
    cam = world.camera_model().scaled(scale)
    L = world.layout
    layout = {"dictionary": L.dictionary, "membrane_style": L.membrane_style}
    if L.membrane_style == "charuco":
        cs = L.membrane_charuco
        layout["charuco"] = {"squares_x": cs.squares_x, "squares_y": cs.squares_y,
                             "square_mm": cs.square_mm, "marker_mm": cs.marker_mm,
                             "first_id": cs.first_id}
    spec = world.specimen_geometry()
    return {
        "format": FORMAT, "scale": scale, "time_s": world.clock.now(),
        "camera": {k: getattr(cam, k) for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                "k1", "k2", "p1", "p2", "k3")},
        "images": images,
        "cell": world.cell_geometry().truth(),
        "cell_pressure_kPa": world.pressure_kPa("cell"),
        "targets": target_truth(world),
        "layout": layout,
        "soil_volume_mm3": spec.soil_volume(),
        "soil_model_volume_mm3": world.soil.volume_mm3,
        "specimen": {"height_mm": spec.height, "bulge_mm": spec.bulge, "slip_mm": spec.slip,
                     "axial_strain": world.soil.axial_strain},
    }
