"""The calibration board's inner corners in one image, X-corners re-measured from their edges.

OpenCV's ChArUco detector places corners with ``cv2.cornerSubPix``, which on sharp images is
biased by the corner's sub-pixel phase (median ≈ 0.04 px on the simulated boards, up to 0.3 px).
``detect_board(..., refine="edges")`` (the default) re-measures each X-corner as the crossing of
the two chessboard edges through it: along each edge, the edge's position in every pixel column
(or row) across it is the dark area in a window spanning the edge (area sampling and any
symmetric blur conserve that area, so the estimate has no phase bias); the two edges are fitted
with quadratics (lens distortion bends them slightly) and intersected. On the simulated
quarter-resolution set it cuts the median corner error from 0.043 to 0.010 px.

Pixels: OpenCV's (centre of the top-left pixel = (0, 0), x right, y down).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from recon.calibration_board import CalibrationBoard

__all__ = ["BoardDetection", "detect_board", "refine_xcorners_edges"]


@dataclass(frozen=True)
class BoardDetection:
    """The board's inner corners found in one image (pixels)."""

    corner_ids: np.ndarray          # (K,) int, OpenCV ChArUco corner ids
    corner_points: np.ndarray       # (K, 2) px
    n_board_markers: int = 0        # markers of this board decoded in the image
    foreign_marker_ids: tuple[int, ...] = ()   # decoded ids of the dictionary not on the board
    n_edge_fallback: int = 0        # corners left at cornerSubPix (edge refinement failed)

    @property
    def n_corners(self) -> int:
        return int(len(self.corner_ids))


def detect_board(image: np.ndarray, board: CalibrationBoard,
                 refine: Literal["edges", "subpix"] = "edges") -> BoardDetection:
    """Find the board's inner corners in an 8-bit grey image (colour images are converted).

    ``refine="subpix"`` keeps OpenCV's cornerSubPix corners; ``"edges"`` re-measures them from
    the two edges through each corner (see the module docstring); a corner whose edges cannot
    be measured (occluded, glare, too blurred) keeps its cornerSubPix position."""
    gray = _as_gray(image)
    cv_board = board.cv_board()
    cc, ci, _, mi = cv2.aruco.CharucoDetector(cv_board).detectBoard(gray)
    marker_ids = [] if mi is None else [int(i) for i in np.ravel(mi)]
    on_board = [i for i in marker_ids if i in board.ids]
    foreign = tuple(sorted(set(marker_ids) - set(on_board)))
    if ci is None or len(ci) == 0:
        return BoardDetection(np.zeros(0, int), np.zeros((0, 2)), len(on_board), foreign)
    ids = np.ravel(ci).astype(int)
    pts = np.asarray(cc, float).reshape(-1, 2)
    n_fallback = 0
    if refine == "edges":
        refined = refine_xcorners_edges(gray, ids, pts, board)
        bad = ~np.isfinite(refined).all(axis=1)
        refined[bad] = pts[bad]
        pts, n_fallback = refined, int(bad.sum())
    elif refine != "subpix":
        raise ValueError(f"refine = {refine!r}: expected 'edges' or 'subpix'")
    return BoardDetection(ids, pts, len(on_board), foreign, n_fallback)


def _as_gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img / 257.0).round()
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def _local_homographies(ids: np.ndarray, pts: np.ndarray, corners_mm: np.ndarray,
                        square_mm: float) -> np.ndarray:
    """(K, 3, 3) board mm → px homographies, each fitted to the detected corners within one
    square (else two) of the corner: local, so lens distortion hardly matters."""
    mm = corners_mm[ids]
    out = np.full((len(ids), 3, 3), np.nan)
    for k in range(len(ids)):
        for reach in (1.01, 2.01):
            near = np.max(np.abs(mm - mm[k]), axis=1) <= reach * square_mm
            if near.sum() >= 4 and np.linalg.matrix_rank(mm[near] - mm[near].mean(0),
                                                         tol=0.1 * square_mm) == 2:
                H, _ = cv2.findHomography(mm[near], pts[near], 0)
                if H is not None:
                    out[k] = H
                    break
    return out


def _apply_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Batched homography: H (K, 3, 3), xy (K, 2) → (K, 2)."""
    p = np.einsum("kij,kj->ki", H, np.column_stack([xy, np.ones(len(xy))]))
    return p[:, :2] / p[:, 2:3]


def refine_xcorners_edges(gray: np.ndarray, ids: np.ndarray, pts: np.ndarray,
                          board: CalibrationBoard, reach: float = 0.65,
                          max_rms_px: float = 0.15) -> np.ndarray:
    """(K, 2) X-corners as crossings of their two edges; NaN rows where that failed.

    Each edge is measured on both sides of the corner from 2·w + 2 px off it (clear of the
    crossing edge) out to ``reach`` of a square, with a window of ±w px across it, w set by the
    white margin between the square and its marker. Both halves are fitted by one quadratic
    across the edge's chord (3-MAD outliers dropped); an edge fitting worse than
    ``max_rms_px`` or losing > 30 % of its samples fails the corner."""
    img = np.asarray(gray, float)
    corners_mm = board.corners_mm()
    s = board.square_mm
    H = _local_homographies(ids, pts, corners_mm, s)
    out = np.full((len(ids), 2), np.nan)
    ok_h = np.isfinite(H).all(axis=(1, 2))
    if not ok_h.any():
        return out
    c_mm = corners_mm[ids]
    # pixels per mm along the board's axes at the corner → window half-width per corner
    scale = np.full(len(ids), np.nan)
    for axis in (0, 1):
        e = np.zeros(2)
        e[axis] = 0.5
        d = np.linalg.norm(_apply_h(H[ok_h], c_mm[ok_h] + e) - _apply_h(H[ok_h], c_mm[ok_h] - e),
                           axis=1)
        scale[ok_h] = np.fmin(scale[ok_h], d) if axis else d
    margin_px = 0.5 * (board.square_mm - board.marker_mm) * scale
    half_w = np.clip(np.floor(margin_px - 1.0), 2, 5)
    for w in np.unique(half_w[ok_h]).astype(int):
        sel = np.nonzero(ok_h & (half_w == w))[0]
        out[sel] = _refine_group(img, pts[sel], c_mm[sel], H[sel], s, w, reach, max_rms_px)
    return out


def _refine_group(img, p0, c_mm, H, s, w, reach, max_rms_px):
    K = len(p0)
    fits = []          # per axis: (t_hat, n_hat, coef (K, 3)), and a per-corner success mask
    good = np.ones(K, bool)
    for axis in (0, 1):
        e = np.zeros(2)
        e[axis] = 1.0
        ends = [_apply_h(H, c_mm + sign * reach * s * e) for sign in (-1.0, 1.0)]
        chord = ends[1] - ends[0]
        t_hat = chord / np.linalg.norm(chord, axis=1, keepdims=True)
        n_hat = np.column_stack([-t_hat[:, 1], t_hat[:, 0]])
        q, valid = [], []
        for b in ends:
            qq, vv = _edge_points(img, p0, b, w, end_margin_px=2 * w + 2)
            good &= vv.sum(axis=1) >= 3
            q.append(qq)
            valid.append(vv)
        q = np.concatenate(q, axis=1) - p0[:, None, :]           # (K, L, 2)
        valid = np.concatenate(valid, axis=1)
        tq = np.einsum("kld,kd->kl", q, t_hat)
        nq = np.einsum("kld,kd->kl", q, n_hat)
        coef, keep, rms = _robust_quadratic(tq, nq, valid)
        good &= (rms <= max_rms_px) & (keep.sum(1) >= np.maximum(8, 0.7 * valid.sum(1)))
        fits.append((t_hat, n_hat, coef))
    # crossing of n_i(x) = poly_i(t_i(x)), x = p − p0, by Newton steps from p0
    x = np.zeros((K, 2))
    for _ in range(20):
        F = np.zeros((K, 2))
        J = np.zeros((K, 2, 2))
        for i, (t_hat, n_hat, c) in enumerate(fits):
            t = np.einsum("kd,kd->k", x, t_hat)
            F[:, i] = np.einsum("kd,kd->k", x, n_hat) - (c[:, 0] + c[:, 1] * t + c[:, 2] * t * t)
            J[:, i] = n_hat - (c[:, 1] + 2 * c[:, 2] * t)[:, None] * t_hat
        with np.errstate(all="ignore"):
            dx = np.linalg.solve(np.where(np.isfinite(J), J, np.eye(2)),
                                 -np.nan_to_num(F)[:, :, None])[:, :, 0]
        x = x + dx
        if np.nanmax(np.abs(dx)) < 1e-9:
            break
    out = p0 + x
    good &= np.isfinite(out).all(axis=1) & (np.linalg.norm(x, axis=1) < w)
    out[~good] = np.nan
    return out


def _robust_quadratic(t, n, valid, iterations: int = 3):
    """Per row, n ≈ c0 + c1 t + c2 t² over the valid samples, 3-MAD outliers dropped."""
    keep = valid.copy()
    A = np.stack([np.ones_like(t), t, t * t], axis=-1)          # (K, L, 3)
    for it in range(iterations + 1):
        wgt = keep.astype(float)
        M = np.einsum("kl,kli,klj->kij", wgt, A, A) + 1e-12 * np.eye(3)
        v = np.einsum("kl,kli,kl->ki", wgt, A, np.where(keep, n, 0.0))
        coef = np.linalg.solve(M, v[:, :, None])[:, :, 0]
        r = n - np.einsum("kli,ki->kl", A, coef)
        if it == iterations:
            break
        rk = np.where(keep, r, np.nan)
        with np.errstate(all="ignore"):
            med = np.nanmedian(rk, axis=1, keepdims=True)
            mad = 1.4826 * np.nanmedian(np.abs(rk - med), axis=1, keepdims=True)
        new_keep = valid & (np.abs(r) <= np.maximum(3.0 * np.nan_to_num(mad), 0.02))
        shrink = new_keep.sum(1) < 7
        new_keep[shrink] = keep[shrink]
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    with np.errstate(all="ignore"):
        rms = np.sqrt(np.sum(np.where(keep, r * r, 0.0), 1) / np.maximum(keep.sum(1), 1))
    return coef, keep, rms


def _edge_points(img, a, b, w, end_margin_px):
    """Sub-pixel points on the straight-ish edges from a[k] towards b[k] (pixels).

    Returns (K, L, 2) points and a (K, L) validity mask. For each pixel column (near-horizontal
    edge) or row (near-vertical) crossing the edge, the position is the dark area in a window
    of 2w + 1 px across it, the dark and light levels taken from the window's ends (a linear
    trend along the edge); windows are re-centred on the measured edge up to three times."""
    K = len(a)
    Hh, Ww = img.shape
    d = b - a
    horizontal = np.abs(d[:, 0]) >= np.abs(d[:, 1])
    ax = np.where(horizontal, 0, 1)
    ac = 1 - ax
    ar = np.arange(K)
    a_ax, a_ac, d_ax, d_ac = a[ar, ax], a[ar, ac], d[ar, ax], d[ar, ac]
    lo, hi = np.minimum(a_ax, a_ax + d_ax), np.maximum(a_ax, a_ax + d_ax)
    m = end_margin_px * np.abs(d_ax) / np.linalg.norm(d, axis=1)
    first, last = np.ceil(lo + m), np.floor(hi - m)
    L = int(max(np.max(last - first) + 1, 1)) if K else 1
    st = first[:, None] + np.arange(L)[None, :]                    # (K, L) along coordinate
    valid = st <= last[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = a_ac[:, None] + (st - a_ax[:, None]) * (d_ac / d_ax)[:, None]
    centre = np.nan_to_num(centre)
    offs = np.arange(-w, w + 1)
    n = len(offs)
    kend = int(np.clip(w - 2, 1, 3))
    n_along = np.where(horizontal, Ww, Hh)[:, None]
    n_across = np.where(horizontal, Hh, Ww)[:, None, None]
    e = centre
    ok = valid
    for _ in range(3):
        ci = np.round(centre).astype(int)
        idx = ci[:, :, None] + offs                                # (K, L, n)
        sti = st.astype(int)
        inside = valid & (sti >= 0) & (sti < n_along) & (idx[:, :, 0] >= 0) \
            & (idx[:, :, -1] < n_across[:, :, 0])
        rows = np.where(horizontal[:, None, None], idx, sti[:, :, None])
        cols = np.where(horizontal[:, None, None], sti[:, :, None], idx)
        prof = img[np.clip(rows, 0, Hh - 1), np.clip(cols, 0, Ww - 1)]   # (K, L, n)
        with np.errstate(all="ignore"):
            step = np.where(inside, prof[:, :, -1] - prof[:, :, 0], np.nan)
            dark_low = ~(np.nanmedian(step, axis=1) < 0)           # dark at the low-index end
        lo_end, hi_end = prof[:, :, :kend].mean(2), prof[:, :, -kend:].mean(2)
        dark = np.where(dark_low[:, None], lo_end, hi_end)
        light = np.where(dark_low[:, None], hi_end, lo_end)
        D, Lv = _linear_trend(st, dark, inside), _linear_trend(st, light, inside)
        contrast = Lv - D
        with np.errstate(all="ignore"):
            med_c = np.nanmedian(np.where(inside, contrast, np.nan), axis=1, keepdims=True)
            f_dark = np.clip((Lv[:, :, None] - prof) / contrast[:, :, None], -0.5, 1.5)
        sums = f_dark.sum(2)
        e = np.where(dark_low[:, None], ci - w - 0.5 + sums, ci - w + n - 0.5 - sums)
        ok = inside & (contrast > 0.3 * med_c) & np.isfinite(e)
        e = np.where(ok, e, centre)
        moved = np.any(ok & (np.round(e) != ci))
        centre = e
        if not moved:
            break
    pts = np.where(horizontal[:, None, None], np.stack([st, e], -1), np.stack([e, st], -1))
    return pts, ok


def _linear_trend(x, y, mask):
    """Per row, the least-squares line through the masked (x, y), evaluated at every x."""
    wgt = mask.astype(float)
    sw = wgt.sum(1, keepdims=True)
    with np.errstate(all="ignore"):
        mx = (wgt * x).sum(1, keepdims=True) / sw
        my = (wgt * np.where(mask, y, 0.0)).sum(1, keepdims=True) / sw
        sxx = (wgt * (x - mx) ** 2).sum(1, keepdims=True)
        sxy = (wgt * (x - mx) * np.where(mask, y - my, 0.0)).sum(1, keepdims=True)
        slope = np.where((sw > 3) & (sxx > 0), sxy / sxx, 0.0)
    return my + slope * (x - mx)
