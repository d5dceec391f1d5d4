"""In-air observations for the bundle adjustment, and the test for a line of sight through the cell.

In-air observations only: the corners of the control markers on the load-frame posts (known 3D
corners: they fix the frame and the scale) and the corners of the cell stickers (tie points,
unknown 3D). Each sticker corner is its own tie point: the corners lie on the wall, while a
sticker's centre lies a chord sagitta (~0.07 mm) inside it. Membrane, pedestal and cap markers
are in water and never enter. An in-air target whose line of sight crosses the cell is
refracted and is excluded (``nominal_cell_crossing`` is the default test); a sticker on the far
side of the cell is excluded by the same test. Units: mm, px.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from recon.observations import ImageDetections
from recon.rig import CellNominal
from recon.targets import TargetLayout

CellCrossing = Callable[[np.ndarray, np.ndarray], np.ndarray]


def nominal_cell_crossing(cell: CellNominal, margin_mm: float = 3.0) -> CellCrossing:
    """``crosses(camera_centre, points)`` for the nominal cell: a vertical cylinder of the outer
    radius + ``margin_mm`` round ``cell.axis_xy_mm`` between the tube's ends (± margin).

    A point's line of sight crosses the cell when the segment from the camera passes inside the
    cylinder *before* reaching the point: for a point on the wall this is the far side (the
    segment's closest approach to the axis lies before the point); a sticker facing the camera
    has a clear line of sight however close it is to the limb.
    """
    r_test = cell.outer_radius_mm + margin_mm
    z_lo, z_hi = cell.z_range_mm[0] - margin_mm, cell.z_range_mm[1] + margin_mm
    axis = np.array(cell.axis_xy_mm, float)

    def crosses(centre: np.ndarray, points: np.ndarray) -> np.ndarray:
        centre = np.asarray(centre, float)
        d = np.asarray(points, float) - centre
        c = centre[:2] - axis
        dd = np.maximum(np.einsum("ij,ij->i", d[:, :2], d[:, :2]), 1e-12)   # vertical: inside or not
        cd = d[:, :2] @ c
        t_star = -cd / dd                      # closest approach to the axis
        disc = cd * cd - dd * (c @ c - r_test * r_test)
        sq = np.sqrt(np.maximum(disc, 0.0))
        lo, hi = np.maximum((-cd - sq) / dd, 0.0), np.minimum((-cd + sq) / dd, 1.0)
        z1, z2 = centre[2] + lo * d[:, 2], centre[2] + hi * d[:, 2]
        z_overlap = (np.maximum(z1, z2) >= z_lo) & (np.minimum(z1, z2) <= z_hi)
        return (disc > 0) & (t_star < 1.0) & (lo < hi) & z_overlap

    return crosses


@dataclass(frozen=True)
class InAirObservations:
    """Corner observations of the control markers and cell stickers, grouped by image, 4
    consecutive rows per marker (OpenCV corner order)."""

    img: np.ndarray                   # (N,) image index (position in the detections)
    pt: np.ndarray                    # (N,) ≥ 0: tie point 4·(sticker slot) + corner; < 0: known
                                      # (control) corner −pt − 1
    uv: np.ndarray                    # (N, 2) pixels
    known: np.ndarray                 # (4·K, 3) the control markers' corners (global mm)
    ctrl_ids: np.ndarray              # (K,) control marker ids, sorted
    sticker_ids: np.ndarray           # cell sticker ids, sorted
    tie_keys: list[tuple[int, int]]   # tie point j → (sticker id, corner k)


def in_air_observations(detections: list[ImageDetections], layout: TargetLayout,
                        control: dict[int, dict[str, np.ndarray]], warnings: list) -> InAirObservations:
    """The in-air corner observations of every image; ``control`` is ``layout.control_markers()``.
    A marker shown more than once in an image is ignored there (a warning says so)."""
    cell_ids = set(layout.cell.ids)
    ctrl_ids = np.array(sorted(control))
    sticker_ids = np.array(sorted(cell_ids), int)
    known = np.concatenate([control[i]["corners"] for i in ctrl_ids])      # (4·K, 3)
    top = int(max(ctrl_ids.max(), sticker_ids.max(initial=0))) + 1
    ctrl_slot, tie_slot = np.full(top, -1), np.full(top, -1)
    ctrl_slot[ctrl_ids] = np.arange(len(ctrl_ids))
    tie_slot[sticker_ids] = np.arange(len(sticker_ids))
    k4 = np.arange(4)
    img_l, pt_l, uv_l = [], [], []
    for i, det in enumerate(detections):
        ids = np.asarray(det.marker_ids, int).ravel()
        corners = np.asarray(det.marker_corners, float).reshape(-1, 4, 2)
        ok = (ids >= 0) & (ids < top)
        ok[ok] = (ctrl_slot[ids[ok]] >= 0) | (tie_slot[ids[ok]] >= 0)
        uniq, counts = np.unique(ids[ok], return_counts=True)
        if (counts > 1).any():
            dup = uniq[counts > 1]
            warnings.append(f"duplicates: image {i} shows marker(s) {dup.tolist()} more than once: "
                            "ignored there")
            ok &= ~np.isin(ids, dup)
        ids, corners = ids[ok], corners[ok]
        c = ctrl_slot[ids]
        pts = np.where((c >= 0)[:, None], -(4 * c[:, None] + k4) - 1, 4 * tie_slot[ids][:, None] + k4)
        img_l.append(np.full(pts.size, i))
        pt_l.append(pts.ravel())
        uv_l.append(corners.reshape(-1, 2))
    img, pt, uv = np.concatenate(img_l), np.concatenate(pt_l), np.concatenate(uv_l)
    if not len(pt):
        raise ValueError("no control or cell-sticker markers in any image: check the layout's "
                         "dictionary and ids against the photos")
    tie_keys = [(int(sticker_ids[j // 4]), j % 4) for j in range(4 * len(sticker_ids))]
    return InAirObservations(img, pt, uv, known, ctrl_ids, sticker_ids, tie_keys)
