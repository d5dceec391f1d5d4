"""Material coordinates of the membrane targets: where each target sits on the unstretched
membrane, from the target layout alone.

A target's layout height ``Z`` (mm above the bottom end face, on the unstretched membrane: ring
heights of an ArUco grid, rows of a ChArUco sheet) is what the surface fit maps to the measured
height along the axis, for the membrane's meridional stretch; its row orders the faceted mesh.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from recon.targets import CharucoSheet, TargetLayout


@dataclass(frozen=True)
class MembraneTarget:
    key: str
    kind: Literal["marker", "corner"]
    Z: float          # height on the unstretched membrane above the bottom end face (mm)
    row: int          # row (ring) index, bottom = 0, for the faceted mesh
    half: float       # marker half size (mm), 0 for corners


@lru_cache(maxsize=8)
def _charuco_geometry(sheet: CharucoSheet, dictionary: str):
    """The sheet's marker ids, marker centres and inner corners (board mm, x right, y down)."""
    board = sheet.cv_charuco_board(dictionary)
    obj = np.array(board.getObjPoints(), dtype=float)[:, :, :2]
    board_ids = np.array(board.getIds()).ravel().astype(int)
    chess = np.array(board.getChessboardCorners(), dtype=float)[:, :2]
    return board_ids, obj.mean(axis=1), chess


def membrane_targets(layout: TargetLayout) -> dict[str, MembraneTarget]:
    """Every membrane target of the layout, keyed as in the points dict."""
    out: dict[str, MembraneTarget] = {}
    if layout.membrane_style == "aruco":
        g = layout.membrane_aruco
        Zs = g.ring_heights_mm()
        for i in g.ids:
            ring = (i - g.first_id) // g.columns
            out[f"marker:{i}"] = MembraneTarget(f"marker:{i}", "marker", float(Zs[ring]), ring,
                                                g.marker_mm / 2)
    else:
        cs = layout.membrane_charuco
        board_ids, centres, chess = _charuco_geometry(cs, layout.dictionary)
        z_top = cs.z_bottom_mm + cs.height_mm
        for i, c in zip(board_ids, centres):
            out[f"marker:{i}"] = MembraneTarget(f"marker:{i}", "marker", float(z_top - c[1]),
                                                -1, cs.marker_mm / 2)
        rows = cs.squares_y - 1
        for i, c in enumerate(chess):
            row = rows - 1 - int(round(c[1] / cs.square_mm)) + 1   # bottom inner row = 0
            out[f"corner:{i}"] = MembraneTarget(f"corner:{i}", "corner", float(z_top - c[1]),
                                                row, 0.0)
    # the four corners of every membrane marker ("marker:<id>:<k>", OpenCV order: top-left,
    # top-right, bottom-right, bottom-left) are points ON the surface, at known heights
    for key, t in list(out.items()):
        if t.kind == "marker":
            for k, dz in enumerate((t.half, t.half, -t.half, -t.half)):
                out[f"{key}:{k}"] = MembraneTarget(f"{key}:{k}", "corner", t.Z + dz, -1, 0.0)
    return out
