"""Analytic textures of the printed targets, area-sampled over each sample's footprint.

A texture is a grid of cells (ArUco bits, chessboard squares) evaluated at a point (u, v) in
the surface's own coordinates (mm); the footprint half-widths (hu, hv) in the same units come
from the pixel's projection. The value is the exact box-filter average of the cell grid over
the footprint rectangle (separable: ≤ 2 × 2 cells while the footprint is under one cell), so
edges land where the geometry puts them, with no bitmap resampling. Values are reflectances
in [0, 1].
"""
from __future__ import annotations

import cv2
import numpy as np

INK = 0.06      # black print
PAPER = 0.93    # white print / label


def marker_bits(dictionary: str, ids, white: float = PAPER) -> dict[int, np.ndarray]:
    """id → (n+2)×(n+2) array of reflectance (border included), row 0 at the top."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = d.markerSize + 2
    out = {}
    for i in ids:
        img = cv2.aruco.generateImageMarker(d, int(i), n)
        out[int(i)] = np.where(img > 127, white, INK).astype(np.float64)
    return out


def _axis_weights(x, h):
    """Cells i0 = floor(x − h) and i0+1: their overlap fractions with [x − h, x + h]."""
    h = np.maximum(h, 1e-9)
    lo, hi = x - h, x + h
    i0 = np.floor(lo)
    w1 = np.clip(hi - (i0 + 1), 0.0, None)   # part in cell i0+1
    w0 = np.minimum(hi, i0 + 1) - lo
    tot = w0 + w1
    return i0.astype(np.int64), w0 / tot, w1 / tot


def box_filtered(x, y, hx, hy, lookup):
    """Σ over the ≤ 2×2 cells under the footprint of lookup(i, j) × overlap weight.

    x, y in cell units (cell (i, j) spans [i, i+1) × [j, j+1)); hx, hy half-widths ≤ 0.5 cells.
    """
    hx = np.minimum(hx, 0.5)
    hy = np.minimum(hy, 0.5)
    i0, wx0, wx1 = _axis_weights(x, hx)
    j0, wy0, wy1 = _axis_weights(y, hy)
    return (wx0 * (wy0 * lookup(i0, j0) + wy1 * lookup(i0, j0 + 1))
            + wx1 * (wy0 * lookup(i0 + 1, j0) + wy1 * lookup(i0 + 1, j0 + 1)))


class MarkerTable:
    """Bit grids of many markers stacked for vectorised lookup, each on a label.

    A label is the marker plus ``quiet`` cells of ``label`` reflectance round it; outside the
    label the surface shows ``background``.
    """

    def __init__(self, dictionary: str, ids, quiet: int, label: float, background: float,
                 white: float = PAPER):
        bits = marker_bits(dictionary, ids, white)
        self.ids = np.array(sorted(bits), dtype=np.int64)
        self.index = {int(i): k for k, i in enumerate(self.ids)}
        n = next(iter(bits.values())).shape[0]
        self.n_marker = n
        self.quiet = quiet
        self.n_label = n + 2 * quiet
        grid = np.full((len(self.ids) + 1, self.n_label + 2, self.n_label + 2), background)
        for i, k in self.index.items():
            grid[k, 1:-1, 1:-1] = label
            grid[k, 1 + quiet:1 + quiet + n, 1 + quiet:1 + quiet + n] = bits[i]
        self.grid = grid   # row len(ids) is "no marker": all background

    def sample(self, k, a, b, ha, hb, marker_mm: float):
        """Reflectance at offsets (a right, b down, mm) from the centre of marker row k.

        k = −1 means no marker near this point (background only)."""
        cell = marker_mm / self.n_marker
        half = self.n_label / 2
        x = a / cell + half + 1.0       # +1: the background ring of the padded grid
        y = b / cell + half + 1.0
        k = np.where(k < 0, len(self.ids), k)
        last = self.n_label + 1

        def lookup(i, j):
            inside = (i >= 0) & (i <= last) & (j >= 0) & (j <= last)
            return np.where(inside, self.grid[k, np.clip(j, 0, last), np.clip(i, 0, last)],
                            self.grid[-1, 0, 0])
        return box_filtered(x, y, ha / cell, hb / cell, lookup)


def charuco_layout(squares_x: int, squares_y: int, square_mm: float, marker_mm: float,
                   dictionary: str, first_id: int):
    """OpenCV's CharucoBoard geometry: marker top-left corners (mm, x right, y down) per marker
    id, chessboard inner corners, and the parity of the black squares."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    ids = np.arange(first_id, first_id + (squares_x * squares_y) // 2, dtype=np.int32)
    board = cv2.aruco.CharucoBoard((squares_x, squares_y), square_mm, marker_mm, d, ids)
    obj = np.array(board.getObjPoints(), dtype=np.float64)[:, :, :2]   # (M, 4, 2)
    board_ids = np.array(board.getIds()).ravel()
    corners = np.array(board.getChessboardCorners(), dtype=np.float64)[:, :2]
    sq0 = np.floor(obj[0].mean(axis=0) / square_mm).astype(int)
    white_parity = int(sq0.sum()) % 2
    return board, board_ids, obj, corners, white_parity


class CharucoTexture:
    """An OpenCV CharucoBoard as a texture in board coordinates (mm, x right, y down)."""

    def __init__(self, squares_x: int, squares_y: int, square_mm: float, marker_mm: float,
                 dictionary: str, first_id: int, outside: float, wrap_x: bool = False):
        (self.board, board_ids, obj, self.corners, self.white_parity) = charuco_layout(
            squares_x, squares_y, square_mm, marker_mm, dictionary, first_id)
        self.nx, self.ny, self.sq, self.mk = squares_x, squares_y, square_mm, marker_mm
        self.outside, self.wrap_x = outside, wrap_x
        self.table = MarkerTable(dictionary, board_ids, quiet=0, label=PAPER, background=PAPER)
        self.square_marker = np.full((squares_y, squares_x), -1, dtype=np.int64)
        self.square_marker_centre = np.zeros((squares_y, squares_x, 2))
        for m, quad in enumerate(obj):
            c = quad.mean(axis=0)
            i, j = (np.floor(c / square_mm)).astype(int)
            self.square_marker[j, i] = self.table.index[int(board_ids[m])]
            self.square_marker_centre[j, i] = c

    def sample(self, xb, yb, hx, hy):
        sq = self.sq
        i = np.floor(xb / sq).astype(int)
        j = np.floor(yb / sq).astype(int)
        if self.wrap_x:
            i = i % self.nx
        inside = (j >= 0) & (j < self.ny) & (i >= 0) & (i < self.nx)
        ic, jc = np.clip(i, 0, self.nx - 1), np.clip(j, 0, self.ny - 1)
        mrow = np.where(inside, self.square_marker[jc, ic], -1)
        centre = self.square_marker_centre[jc, ic]
        ma, mb = xb - centre[:, 0], yb - centre[:, 1]
        reach = self.mk / 2
        in_marker = (mrow >= 0) & (np.abs(ma) < reach + hx) & (np.abs(mb) < reach + hy)

        def squares(ii, jj):
            if self.wrap_x:
                ii = ii % self.nx
            white = ((ii + jj) % 2) == self.white_parity
            on = (jj >= 0) & (jj < self.ny) & (ii >= 0) & (ii < self.nx)
            return np.where(on, np.where(white, PAPER, INK), self.outside)

        out = box_filtered(xb / sq, yb / sq, hx / sq, hy / sq, squares)
        if in_marker.any():
            out[in_marker] = self.table.sample(mrow[in_marker], ma[in_marker], mb[in_marker],
                                               hx[in_marker], hy[in_marker], self.mk)
        return out
