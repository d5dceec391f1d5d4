"""ArUco markers in one image: coarse detection by OpenCV, then sub-pixel corners.

Markers are found by OpenCV's ArUco detector (on a 2×-reduced copy of images larger than
``DETECT_MAX_SIDE_PX``: detection only needs the id and a rough outline) and then refined on the
full image by fitting the four outer edges of the black border (``recon.edge_fit``) and
intersecting them. ``CORNER_REFINE_SUBPIX`` is not used: on an L-shaped corner it is pulled
~0.2 px inward.

Pixels follow OpenCV: the centre of the top-left pixel is (0, 0). A marker's measured point is
the intersection of its refined corners' diagonals (the chord-plane bias of a marker on a curved
surface is corrected in 3D, not here).
"""
from __future__ import annotations

import cv2
import numpy as np

from recon.edge_fit import (BENT_EDGE_F, BENT_EDGE_MIN_PX, HW_MAX, HW_MIN, QUAD, bend_f,
                            edge_points, fit_curves, frame, intersect, reject_rough,
                            sample_segments)

DETECT_MAX_SIDE_PX = 2600    # images with a longer side are detected at half size, refined at full


def detector_parameters() -> cv2.aruco.DetectorParameters:
    """ArUco detector settings: no OpenCV corner refinement (ours follows); thresholds tuned."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    p.adaptiveThreshWinSizeMin = 5
    p.adaptiveThreshWinSizeMax = 21
    p.adaptiveThreshWinSizeStep = 16
    p.minMarkerPerimeterRate = 0.02
    return p


def detect_markers_coarse(img8: np.ndarray, detector, max_side_px: int = DETECT_MAX_SIDE_PX):
    """ArUco ids and rough corners (full-image pixels); large images are detected at half size."""
    h, w = img8.shape
    f = 2 if max(h, w) > max_side_px else 1
    small = img8 if f == 1 else cv2.resize(img8, (w // f, h // f), interpolation=cv2.INTER_AREA)
    corners, ids, _ = detector.detectMarkers(small)
    if ids is None or len(ids) == 0:
        return np.zeros(0, int), np.zeros((0, 4, 2))
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    return np.asarray(ids).ravel().astype(int), (c + 0.5) * f - 0.5


def refine_marker_corners(img: np.ndarray, corners: np.ndarray, bits: int,
                          margin_bits: np.ndarray | None = None) -> np.ndarray:
    """``refine_marker_corners_and_bends`` with the bent markers' rows NaN: (M, 4, 2)."""
    p, bent = refine_marker_corners_and_bends(img, corners, bits, margin_bits)
    p[bent] = np.nan
    return p


def refine_marker_corners_and_bends(img: np.ndarray, corners: np.ndarray, bits: int,
                                    margin_bits: np.ndarray | None = None):
    """Sub-pixel marker corners from the four outer edges of each marker's black border.

    corners: (M, 4, 2) approximate corners (OpenCV order, within ~1 px); bits: cells across a
    marker including the border (markerSize + 2); margin_bits: (M,) white margin round each marker
    in bits (≥ 1 assumed where unknown). Each edge is located in windows across it that stay
    inside the border ring and its margin, fitted with a quadratic (a line when short), and
    adjacent edges are intersected. Edges much rougher than the image's others fail. Returns
    ((M, 4, 2) corners, NaN where an edge failed; (M,) bent: an edge that a quartic fits better
    than ``BENT_EDGE_F`` and by more than ``BENT_EDGE_MIN_PX`` — a shear band across the marker
    — whose corners are off although the edge fits; still good enough to predict from)."""
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        return c.copy(), np.zeros(0, bool)
    margin = np.ones(M) if margin_bits is None else np.minimum(np.asarray(margin_bits, float), 1.0)
    a = c.reshape(-1, 2)                                   # edge k: corner k → corner k+1
    b = np.roll(c, -1, axis=1).reshape(-1, 2)
    t_hat, n_hat, length = frame(a, b)
    side = length.reshape(M, 4)
    across_len = np.minimum(np.roll(side, 1, 1), np.roll(side, -1, 1))   # sides k−1, k+1
    ring = across_len / bits * margin[:, None]
    # windows stay inside the border ring and the white margin, clear of the blur at their ends
    hw = np.clip(np.floor(ring - 2.0), HW_MIN, HW_MAX).astype(np.int64).ravel()
    prev = ((np.arange(4)[None] - 1) % 4 + 4 * np.arange(M)[:, None]).ravel()
    nxt = ((np.arange(4)[None] + 1) % 4 + 4 * np.arange(M)[:, None]).ravel()
    d_edge = b - a
    seg, horiz, st, c0 = sample_segments(a, b, hw, [(a, d_edge[prev]), (b, d_edge[nxt])])
    centre = c.mean(1)
    inward = centre.repeat(4, 0) - 0.5 * (a + b)              # towards the dark marker
    ac = np.where(horiz, 1, 0)
    dark_high = inward[seg, ac] > 0
    pts, ok = edge_points(img, horiz, st, c0, dark_high, seg, 4 * M, hw[seg])
    origin = 0.5 * (a + b)
    scale = 0.5 * length
    g = seg[ok]
    curves, rms, _, _, good, _ = fit_curves(pts[ok], g, 4 * M, origin, t_hat, n_hat, scale,
                                            np.full(4 * M, QUAD))
    good = reject_rough(good, rms)      # a bent edge would put its corners off
    # a shear band across the marker bends an edge into an S that a quadratic smooths over
    # (consistently in every view, so no residual shows the corners' error): a quartic's F test
    f, excess_px = bend_f(pts[ok], g, 4 * M, origin, t_hat, n_hat, scale)
    bent = ((f > BENT_EDGE_F) & (excess_px > BENT_EDGE_MIN_PX)).reshape(M, 4).any(1)
    p = intersect(a, curves.take(prev), curves)
    p[~(good[prev] & good)] = np.nan
    moved = np.linalg.norm(p - a, axis=1) > np.maximum(3.0, 0.15 * across_len.ravel())
    p[moved] = np.nan
    return p.reshape(M, 4, 2), bent


def diagonal_centres(corners: np.ndarray) -> np.ndarray:
    """(M, 4, 2) quadrilaterals → (M, 2) intersections of the diagonals 0–2 and 1–3."""
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    d1 = c[:, 2] - c[:, 0]
    d2 = c[:, 3] - c[:, 1]
    r = c[:, 1] - c[:, 0]
    den = d1[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * d1[:, 1]
    s = (r[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * r[:, 1]) / np.where(den == 0, np.nan, den)
    return c[:, 0] + s[:, None] * d1
