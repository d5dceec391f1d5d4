"""Target detection in one image: ArUco markers and ChArUco-style membrane corners, sub-pixel.

The image-level job: find the layout's markers (``recon.markers``: OpenCV's ArUco detector, then
sub-pixel corners from the four edges of each black border), keep those that belong to the
layout and are seen once, and, for a ChArUco membrane, measure the board's X-corners from the
markers round them (``recon.charuco_corners``). Both refinements locate edges with the
phase-unbiased pixel sums of ``recon.edge_fit``. What was dropped, and why, is said in the
detections' ``warnings``.

Pixels follow OpenCV: the centre of the top-left pixel is (0, 0). A marker's measured point is
the intersection of its refined corners' diagonals (the chord-plane bias of a marker on a curved
surface is corrected in 3D, not here).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from recon.charuco_corners import BoardGeometry, CornerStats, board_geometry, refine_charuco_corners
from recon.markers import (DETECT_MAX_SIDE_PX, detect_markers_coarse, detector_parameters,
                           diagonal_centres, refine_marker_corners,
                           refine_marker_corners_and_bends)
from recon.observations import ImageDetections
from recon.targets import TargetLayout

__all__ = [
    "detect_image", "detect_markers_coarse", "detector_parameters", "refine_marker_corners",
    "diagonal_centres", "refine_charuco_corners", "CornerStats", "DETECT_MAX_SIDE_PX",
]


@dataclass(frozen=True)
class _Layout:
    detector: cv2.aruco.ArucoDetector
    valid_ids: frozenset
    bits: int                   # cells across a marker including its black border
    margin_bits: dict           # id → white margin round the marker in bits, where it is known
    board: BoardGeometry | None


@lru_cache(maxsize=8)
def _layout_info(layout: TargetLayout) -> _Layout:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    detector = cv2.aruco.ArucoDetector(d, detector_parameters())
    valid = frozenset(int(i) for ids in layout.ids_by_group().values() for i in ids)
    bits = int(d.markerSize) + 2
    margin: dict[int, float] = {}
    board = None
    if layout.membrane_style == "charuco":
        board = board_geometry(layout)
        cs = layout.membrane_charuco
        m = 0.5 * (cs.square_mm - cs.marker_mm) / (cs.marker_mm / bits)
        margin = {int(i): m for i in cs.ids}
    return _Layout(detector, valid, bits, margin, board)


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image of shape {img.shape}: expected a gray (H, W) or BGR image")
    return img


def _to_uint8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def detect_image(image: np.ndarray, layout: TargetLayout, image_index: int = 0) -> ImageDetections:
    """All targets of ``layout`` visible in one image (gray or BGR array), sub-pixel."""
    gray = _gray(image)
    info = _layout_info(layout)
    img8 = _to_uint8(gray)
    ids, coarse = detect_markers_coarse(img8, info.detector)
    warnings: list[str] = []
    known = np.array([i in info.valid_ids for i in ids], bool)
    ignored = tuple(sorted({int(i) for i in ids[~known]}))
    ids, coarse = ids[known], coarse[known]
    uniq, counts = np.unique(ids, return_counts=True)
    dup = uniq[counts > 1]
    single = ~np.isin(ids, dup)
    ids, coarse = ids[single], coarse[single]
    margin = np.array([info.margin_bits.get(int(i), 1.0) for i in ids])
    refined, bent = refine_marker_corners_and_bends(gray, coarse, info.bits, margin)
    fitted = np.isfinite(refined).all((1, 2))
    fine = fitted & ~bent
    if (~fitted).any():
        warnings.append(f"{int((~fitted).sum())} markers dropped: an edge fit failed or is not "
                        "smooth (occlusion, shear band, foreshortening) "
                        f"(ids {', '.join(str(int(i)) for i in ids[~fitted])})")
    if (fitted & bent).any():
        warnings.append(f"{int((fitted & bent).sum())} markers dropped: an edge bends (shear "
                        f"band?) (ids {', '.join(str(int(i)) for i in ids[fitted & bent])})")
    order = np.argsort(ids[fine], kind="stable")
    m_ids, m_corners = ids[fine][order], refined[fine][order]
    c_ids, c_pts = np.zeros(0, int), np.zeros((0, 2))
    if info.board is not None:
        # a bent marker's corners are off by a fraction of a pixel: good enough to predict from
        c_ids, c_pts, st = refine_charuco_corners(gray, info.board,
                                                  dict(zip(ids[fitted], refined[fitted])))
        if st.unreliable:
            warnings.append(f"{st.unreliable} of {st.predicted} board corners dropped: local "
                            "prediction unreliable (markers foreshortened or inconsistent)")
        if st.failed:
            warnings.append(f"{st.failed} of {st.predicted} board corners dropped: X-corner "
                            "edge fit failed (occluded, blurred or too foreshortened)")
        if st.stepped:
            warnings.append(f"{st.stepped} of {st.predicted} board corners dropped: an edge "
                            "steps next to the corner (shear band?)")
    h, w = gray.shape
    return ImageDetections(image_index=image_index, width=w, height=h, marker_ids=m_ids,
                           marker_corners=m_corners, marker_centres=diagonal_centres(m_corners),
                           corner_ids=c_ids, corner_points=c_pts, ignored_ids=ignored,
                           duplicate_ids=tuple(int(i) for i in dup), warnings=tuple(warnings))
