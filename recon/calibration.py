"""Camera calibration from ChArUco board photos: OpenCV's calibration and an outlier report.

Pure functions on corner detections and small frozen dataclasses; no file I/O (see
``photosoil_lab/cmd_calibrate.py`` for the command and the camera file). The parts:
``recon.calibration_board`` (the printed board), ``recon.board_detect`` (its corners in one
image, X-corners re-measured from their edges), this module (the camera from many images, with
the images it left out and why) and ``recon.photomodeler`` (a PhotoModeler calibration as an
OpenCV camera). The names of all four are importable from here.

Board frame: OpenCV's ``CharucoBoard`` (x right, y down, z into the board, origin at the board's
top-left corner), mm. Pixels: OpenCV's (centre of the top-left pixel = (0, 0), x right, y down).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from recon.board_detect import (BoardDetection, detect_board,  # noqa: F401 (re-exported)
                                refine_xcorners_edges)
from recon.calibration_board import CalibrationBoard
from recon.camera import CameraModel, Pose
from recon.photomodeler import PhotoModelerCamera, camera_from_photomodeler

__all__ = [
    "CalibrationBoard", "BoardDetection", "CalibrationOutlier", "CalibrationResult",
    "CalibrationError", "detect_board", "calibrate_charuco", "PhotoModelerCamera",
    "camera_from_photomodeler",
]


class CalibrationError(ValueError):
    """Calibration cannot proceed: the message says what was wrong and what to do."""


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
