"""Camera calibration: ChArUco board detection and calibration, and PhotoModeler import.

Pure functions on image arrays and small frozen dataclasses; no file I/O (see
``photosoil_lab/cmd_calibrate.py`` for the command and the camera file).

Board frame: OpenCV's ``CharucoBoard`` (x right, y down, z into the board, origin at the board's
top-left corner), mm. Pixels: OpenCV's (centre of the top-left pixel = (0, 0), x right, y down).

X-corner refinement. OpenCV's ChArUco detector places corners with ``cv2.cornerSubPix``, which
on sharp images is biased by the corner's sub-pixel phase (median ≈ 0.04 px on the simulated
boards, up to 0.3 px). ``detect_board(..., refine="edges")`` (the default) re-measures each
X-corner as the crossing of the two chessboard edges through it: along each edge, the edge's
position in every pixel column (or row) across it is the dark area in a window spanning the edge
(area sampling and any symmetric blur conserve that area, so the estimate has no phase bias);
the two edges are fitted with quadratics (lens distortion bends them slightly) and intersected.
On the simulated quarter-resolution set it cuts the median corner error from 0.043 to 0.010 px.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence

import cv2
import numpy as np

from recon.camera import CameraModel, Pose
from recon.targets import DICTIONARY_SIZES

__all__ = [
    "CalibrationBoard", "BoardDetection", "CalibrationOutlier", "CalibrationResult",
    "CalibrationError", "detect_board", "calibrate_charuco", "PhotoModelerCamera",
    "camera_from_photomodeler",
]


class CalibrationError(ValueError):
    """Calibration cannot proceed: the message says what was wrong and what to do."""


# ----------------------------------------------------------------------------------------------
# The board
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationBoard:
    """A printed OpenCV ChArUco board: squares_x × squares_y squares, markers in the white ones."""

    squares_x: int = 11
    squares_y: int = 8
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_5X5_1000"
    first_id: int = 0              # marker k of the board has id first_id + k
    legacy_pattern: bool = False   # boards from OpenCV < 4.6 or calib.io with an even row count

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"board of {self.squares_x}×{self.squares_y} squares: "
                             "expected at least 3×3")
        if not 0 < self.marker_mm < self.square_mm:
            raise ValueError(f"marker_mm = {self.marker_mm}: expected between 0 and square_mm "
                             f"({self.square_mm})")
        if self.dictionary not in DICTIONARY_SIZES:
            raise ValueError(f"dictionary = {self.dictionary!r}: expected one of "
                             + ", ".join(DICTIONARY_SIZES))
        last = self.first_id + self.n_markers - 1
        if self.first_id < 0 or last >= DICTIONARY_SIZES[self.dictionary]:
            raise ValueError(f"marker ids {self.first_id}–{last} do not fit in {self.dictionary} "
                             f"(ids 0–{DICTIONARY_SIZES[self.dictionary] - 1})")

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.n_markers)

    def describe(self) -> str:
        return (f"{self.squares_x}×{self.squares_y} squares of {self.square_mm:g} mm, markers "
                f"{self.marker_mm:g} mm, {self.dictionary} ids {self.ids.start}–{self.ids.stop - 1}"
                + (", legacy pattern" if self.legacy_pattern else ""))

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        ids = np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm),
                                       float(self.marker_mm), d, ids)
        board.setLegacyPattern(bool(self.legacy_pattern))
        return board

    def corners_mm(self) -> np.ndarray:
        """(Nc, 2) inner chessboard corners in board order (= OpenCV ChArUco corner ids), mm."""
        return np.asarray(self.cv_board().getChessboardCorners(), float).reshape(-1, 3)[:, :2]


# ----------------------------------------------------------------------------------------------
# Detection
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationOutlier:
    index: int        # position of the image in the input sequence
    reason: str


@dataclass(frozen=True)
class CalibrationResult:
    camera: CameraModel
    rms_px: float                               # over all corners of the images used
    per_image_rms_px: tuple[float, ...]         # per input image; NaN if never usable
    outliers: tuple[CalibrationOutlier, ...]
    n_corners: int                              # corners in the final calibration
    n_images_used: int
    poses: tuple[Pose | None, ...] = ()         # board → camera per input image (None if dropped)
    intrinsics_std: dict = field(default_factory=dict)   # 1-σ of fx, fy, cx, cy, k1, … (px, -)

    @property
    def outlier_indices(self) -> tuple[int, ...]:
        return tuple(o.index for o in self.outliers)


_INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def calibrate_charuco(detections: Sequence[BoardDetection], board: CalibrationBoard,
                      image_size: tuple[int, int], *, fix_k3: bool = True,
                      fix_tangential: bool = False, min_corners: int = 12,
                      outlier_factor: float = 3.0, outlier_floor_px: float = 0.05,
                      min_images: int = 3) -> CalibrationResult:
    """Calibrate one camera (OpenCV model) from ChArUco corners seen in several images.

    ``image_size`` = (width, height) px. Images with fewer than ``min_corners`` corners, or all
    corners on one line, are left out; after a first calibration, images whose RMS
    reprojection error exceeds ``outlier_factor`` × the median (and ``outlier_floor_px``, so
    that a uniformly excellent set loses nothing) are dropped and the camera is refined once.
    ``per_image_rms_px`` holds the final calibration's value for images used, the first pass's
    for images dropped as RMS outliers, NaN for the others.

    k3 is fixed at 0 by default: with the narrow field of a photogrammetric lens (r² ≲ 0.1 in
    normalised units) k1, k2 and k3 are nearly collinear and a free k3 only adds noise."""
    width, height = int(image_size[0]), int(image_size[1])
    corners_mm = board.corners_mm()
    n = len(detections)
    outliers: list[CalibrationOutlier] = []
    usable: list[int] = []
    for i, det in enumerate(detections):
        ids = np.asarray(det.corner_ids, int).ravel()
        if len(ids) < min_corners:
            outliers.append(CalibrationOutlier(i, f"only {len(ids)} board corners "
                                                  f"(need ≥ {min_corners})"))
            continue
        if ids.max() >= len(corners_mm) or ids.min() < 0:
            raise CalibrationError(f"image {i}: corner id {ids.max()} is not on the board "
                                   f"({board.describe()})")
        mm = corners_mm[ids]
        if np.linalg.matrix_rank(mm - mm.mean(0), tol=0.5 * board.square_mm) < 2:
            outliers.append(CalibrationOutlier(i, "all corners lie on one line"))
            continue
        usable.append(i)
    _need(usable, n, min_images, outliers)

    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    if fix_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST

    def run(indices):
        obj = [np.column_stack([corners_mm[np.asarray(detections[i].corner_ids, int).ravel()],
                                np.zeros(len(detections[i].corner_ids))]).astype(np.float32)
               for i in indices]
        img = [np.asarray(detections[i].corner_points, np.float32).reshape(-1, 1, 2)
               for i in indices]
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        _, K, dist, rvecs, tvecs, std_in, _, _ = cv2.calibrateCameraExtended(
            obj, img, (width, height), None, None, flags=flags, criteria=crit)
        dist = np.ravel(dist)
        camera = CameraModel(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                             float(K[1, 2]), *(float(v) for v in dist[:5]))
        per, sq, count = {}, 0.0, 0
        for i, o, p, rv, tv in zip(indices, obj, img, rvecs, tvecs):
            uv, _ = cv2.projectPoints(o, rv, tv, K, dist)
            r2 = np.sum((uv.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)
            per[i] = float(np.sqrt(r2.mean()))
            sq, count = sq + float(r2.sum()), count + len(r2)
        poses = {i: Pose(R=cv2.Rodrigues(rv)[0], t=np.ravel(tv).astype(float))
                 for i, rv, tv in zip(indices, rvecs, tvecs)}
        std = {name: float(v) for name, v in zip(_INTRINSIC_NAMES, np.ravel(std_in)[:9])}
        return camera, per, float(np.sqrt(sq / count)), count, poses, std

    camera, per, rms, count, poses, std = run(usable)
    median = float(np.median([per[i] for i in usable]))
    limit = max(outlier_factor * median, outlier_floor_px)
    dropped = [i for i in usable if per[i] > limit]
    first_pass = dict(per)
    if dropped:
        for i in dropped:
            outliers.append(CalibrationOutlier(
                i, f"RMS {per[i]:.3f} px > {outlier_factor:g} × median {median:.3f} px"))
        usable = [i for i in usable if i not in dropped]
        _need(usable, n, min_images, outliers)
        camera, per, rms, count, poses, std = run(usable)
    per_image = tuple(per.get(i, first_pass.get(i, float("nan"))) for i in range(n))
    return CalibrationResult(camera, rms, per_image,
                             tuple(sorted(outliers, key=lambda o: o.index)), count, len(usable),
                             tuple(poses.get(i) for i in range(n)), std)


def _need(usable, n, min_images, outliers):
    if len(usable) < min_images:
        why = "; ".join(f"image {o.index}: {o.reason}" for o in outliers[:6])
        raise CalibrationError(
            f"only {len(usable)} of {n} images are usable for calibration (need ≥ {min_images})"
            + (f" — {why}" if why else "")
            + ". Photograph the whole board from more viewpoints (tilted 20–40°, filling the "
              "frame), or check that the board description matches the printed board.")


# ----------------------------------------------------------------------------------------------
# PhotoModeler import
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PhotoModelerCamera:
    """A PhotoModeler-style calibration (the paper's Table 2 and Eq. 1, 2, 29).

    Conventions assumed (PhotoModeler's help: "the principal point is relative to the upper-left
    corner of the image"; the paper's Eq. 1–2):
    - format coordinates x', y' in mm from the upper-left corner of the sensor (the outer corner
      of the top-left pixel), x' right, y' down: x' = (u + 0.5)·Fw/M, y' = (v + 0.5)·Fh/N for
      OpenCV pixel (u, v);
    - Eq. 29 acts on x = x' − Px and, by default, y = Py − y' (the photogrammetric y-up axis of
      Eq. 2); ``y_up=False`` takes y = y' − Py instead. Only the decentring terms depend on
      this: y-up is the same as y-down with P2 → −P2;
    - Eq. 29 is a correction, distorted → ideal, in mm: x_c = x + x(K1 r² + K2 r⁴) + P1(r² + 2x²)
      + 2 P2 x y, y_c = y + y(K1 r² + K2 r⁴) + P2(r² + 2y²) + 2 P1 x y, and the ideal image of a
      ray with direction (X, Y, Z) in the camera frame is x_c = f·X/Z (y likewise, in its axis).
    """

    f_mm: float
    format_w_mm: float
    format_h_mm: float
    width_px: int
    height_px: int
    px_mm: float
    py_mm: float
    K1: float = 0.0      # mm⁻²
    K2: float = 0.0      # mm⁻⁴
    P1: float = 0.0      # mm⁻¹
    P2: float = 0.0      # mm⁻¹
    y_up: bool = True

    def __post_init__(self) -> None:
        for name in ("f_mm", "format_w_mm", "format_h_mm", "width_px", "height_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected > 0")

    def correct_pixels(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted OpenCV pixels → ideal normalised coordinates (x right, y down), by Eq. 29."""
        x = (np.asarray(u, float) + 0.5) * self.format_w_mm / self.width_px - self.px_mm
        y = (np.asarray(v, float) + 0.5) * self.format_h_mm / self.height_px - self.py_mm
        sy = -1.0 if self.y_up else 1.0
        y = sy * y
        r2 = x * x + y * y
        radial = self.K1 * r2 + self.K2 * r2 * r2
        xc = x + x * radial + self.P1 * (r2 + 2 * x * x) + 2 * self.P2 * x * y
        yc = y + y * radial + self.P2 * (r2 + 2 * y * y) + 2 * self.P1 * x * y
        return xc / self.f_mm, sy * yc / self.f_mm

    def to_opencv(self, fit_k3: bool = True, grid: int = 81) -> tuple[CameraModel, float]:
        """The OpenCV camera closest to this one, and the largest disagreement over the frame (px).

        fx, fy, cx, cy follow exactly from f, the format and the principal point. OpenCV's model
        distorts ideal → distorted in normalised coordinates, the inverse direction of Eq. 29,
        and the inverse of a polynomial is not one of the same form; k1, k2, p1, p2 (and k3)
        are fitted by linear least squares, in pixels, so that OpenCV's distortion of the
        Eq. 29-corrected point of every pixel on a grid over the frame lands back on the pixel.
        For the paper's Table 2 the largest miss is ≈ 0.012 px (0.018 px without k3)."""
        M, N = self.width_px, self.height_px
        fx = self.f_mm * M / self.format_w_mm
        fy = self.f_mm * N / self.format_h_mm
        cx = self.px_mm * M / self.format_w_mm - 0.5
        cy = self.py_mm * N / self.format_h_mm - 0.5
        gx = np.linspace(-0.5, M - 0.5, grid)
        gy = np.linspace(-0.5, N - 0.5, max(int(grid * N / M), 9))
        u, v = (a.ravel() for a in np.meshgrid(gx, gy))
        xn, yn = self.correct_pixels(u, v)
        xd, yd = (u - cx) / fx, (v - cy) / fy
        r2 = xn * xn + yn * yn
        # OpenCV: xd − xn = xn(k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 xn yn + p2 (r² + 2 xn²), y likewise
        Ax = np.column_stack([xn * r2, xn * r2**2, 2 * xn * yn, r2 + 2 * xn * xn, xn * r2**3]) * fx
        Ay = np.column_stack([yn * r2, yn * r2**2, r2 + 2 * yn * yn, 2 * xn * yn, yn * r2**3]) * fy
        A = np.vstack([Ax, Ay])[:, :5 if fit_k3 else 4]
        b = np.concatenate([(xd - xn) * fx, (yd - yn) * fy])
        coef = np.linalg.lstsq(A, b, rcond=None)[0]
        k1, k2, p1, p2 = coef[:4]
        k3 = coef[4] if fit_k3 else 0.0
        camera = CameraModel(M, N, fx, fy, cx, cy, float(k1), float(k2), float(p1), float(p2),
                             float(k3))
        xd_hat, yd_hat = camera.distort_normalized(xn, yn)
        miss = np.hypot((xd_hat - xd) * fx, (yd_hat - yd) * fy)
        return camera, float(miss.max())


def camera_from_photomodeler(f_mm: float, format_w_mm: float, format_h_mm: float,
                             width_px: int, height_px: int, px_mm: float, py_mm: float,
                             K1: float = 0.0, K2: float = 0.0, P1: float = 0.0, P2: float = 0.0,
                             y_up: bool = True) -> CameraModel:
    """OpenCV camera from PhotoModeler parameters (see ``PhotoModelerCamera`` for conventions)."""
    return PhotoModelerCamera(f_mm, format_w_mm, format_h_mm, width_px, height_px, px_mm, py_mm,
                              K1, K2, P1, P2, y_up).to_opencv()[0]
