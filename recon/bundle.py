"""Camera poses and cell-sticker coordinates by sparse bundle adjustment (issue 3, step 3).

In-air observations only (``recon.in_air``): the control markers' corners (known) and the cell
stickers' corners (tie points); an observation whose line of sight crosses the cell is refracted
and excluded. First poses by PnP and first tie points (``recon.bundle_init``), then the sparse
Levenberg–Marquardt of ``recon.bundle_solver`` on the reprojection error. Gross outliers (> 6 σ)
are rejected and the adjustment repeated; then each marker gets its own variance per image
coordinate from its residuals (detection noise differs between markers and between u and v) and
the last solve is weighted by them; the poses' and tie points' covariance comes from its final
normal equations. Units: mm, px. The unsplit module's names, private ones included, are
importable from here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.bundle_init import initial_orientation, pnp, triangulate_rays, wall_guess
from recon.bundle_solver import (LOSSES, BundleProblem, covariance, exp_so3, marker_weights,
                                 robust_loss, segments, solve, sum_by)
from recon.camera import CameraModel, Pose
from recon.in_air import CellCrossing, InAirObservations, in_air_observations, nominal_cell_crossing
from recon.observations import ImageDetections
from recon.rig import CellNominal
from recon.targets import TargetLayout

__all__ = [
    "adjust", "BundleResult", "LOSSES", "CellCrossing", "nominal_cell_crossing",
    "InAirObservations", "in_air_observations",
]

# the unsplit module's private names, for callers that still import them
_exp_so3, _robust, _segments, _sum_by = exp_so3, robust_loss, segments, sum_by
_Problem, _solve, _covariance, _marker_weights = BundleProblem, solve, covariance, marker_weights
_pnp, _triangulate, _wall_guess = pnp, triangulate_rays, wall_guess


@dataclass(frozen=True)
class BundleResult:
    poses: list[Pose | None]          # per image (position in ``detections``); None = dropped
    dropped: dict[int, str]           # image index → reason
    # "marker:<id>:<k>": sticker corner k (OpenCV order), on the wall; "marker:<id>": the mean of
    # its four corners (the chord-plane centre, ~sagitta inside the wall), when all four resolved
    tie_points: dict[str, np.ndarray]
    tie_sigma: dict[str, np.ndarray]  # standard uncertainty per coordinate (mm)
    image_rms_px: dict[int, float]    # per-image reprojection RMS of the observations used
    rms_px: float
    n_observations: int
    excluded_refracted: int           # in-air observations whose line of sight crosses the cell
    warnings: tuple[str, ...]
    # per image: σ of the camera centre (x, y, z mm) and of the rotation (3 camera-frame angles, °)
    pose_sigma: dict[int, np.ndarray] = field(default_factory=dict)
    sigma0_px: float = float("nan")   # a-posteriori σ of one image coordinate (px)


def adjust(camera: CameraModel, detections: list[ImageDetections], layout: TargetLayout,
           cell: CellNominal, cell_surface: CellCrossing | None = None, loss: str = "soft_l1",
           f_scale_px: float | None = None, min_control_markers: int = 4, max_image_rms_px: float = 2.0,
           outlier_sigma: float = 6.0, margin_mm: float = 3.0,
           per_marker_variance: bool = True) -> BundleResult:
    """Orient every image and measure the cell stickers' corners against the control targets.

    ``detections[i]`` is image i (poses, ``dropped`` and the per-image dicts are keyed by that
    position). ``loss`` is one of ``LOSSES``, bending at ``f_scale_px`` (None: 0.5 px for the
    first round, then twice the robust σ of the residuals). ``cell_surface(centre, points) → mask`` replaces the nominal-cylinder line-of-sight
    test (``nominal_cell_crossing``). An image with fewer than ``min_control_markers`` control
    markers is oriented by resection on the tie points, or dropped with a reason. Observations
    farther than ``outlier_sigma`` σ (and 1 px) from their projection are rejected; an image whose
    RMS stays above ``max_image_rms_px`` is dropped as diverged.
    """
    if loss not in LOSSES:
        raise ValueError(f"loss = {loss!r}: expected one of {', '.join(LOSSES)}")
    if len(detections) < 2:
        raise ValueError(f"{len(detections)} image(s): bundle adjustment needs at least 2")
    for i, det in enumerate(detections):
        if (det.width, det.height) != (camera.width, camera.height):
            raise ValueError(f"image {i}: {det.width}×{det.height} px but the camera model is for "
                             f"{camera.width}×{camera.height} px: use a camera file for this size "
                             "(CameraModel.scaled)")
    control = layout.control_markers()
    if not control:
        raise ValueError("the target layout has no control markers: the frame cannot be fixed")
    crosses = cell_surface or nominal_cell_crossing(cell, margin_mm)
    n = len(detections)
    warnings: list[str] = []

    obs = in_air_observations(detections, layout, control, warnings)
    img, pt, uv, known = obs.img, obs.pt, obs.uv, obs.known
    ctrl_ids, sticker_ids, tie_keys = obs.ctrl_ids, obs.sticker_ids, obs.tie_keys
    m_all = len(tie_keys)
    is_ctrl = pt < 0
    poses, dropped, refracted, xyz, X0 = initial_orientation(camera, obs, n, cell, crosses,
                                                             min_control_markers, warnings)

    # ---- adjust; reject outliers and diverged images; repeat ----
    use = ~refracted
    n_outliers = 0
    high_rms = ""
    f_scale = 0.5 if f_scale_px is None else f_scale_px
    max_rounds = 5
    for round_ in range(max_rounds):
        oriented = np.array([p is not None for p in poses])
        use &= oriented[img] & np.isfinite(xyz).all(axis=1)
        if m_all:   # a tie point needs two images
            n_views = np.bincount(pt[use & ~is_ctrl], minlength=m_all)
            use &= is_ctrl | (n_views[pt.clip(0)] >= 2)
        per_img = np.bincount(img[use], minlength=n)
        for i in np.flatnonzero(oriented & (per_img < 8)):
            dropped[int(i)] = f"too few usable in-air observations ({per_img[i]}) after exclusions"
            poses[i] = None
        oriented = np.array([p is not None for p in poses])
        use &= oriented[img]
        if oriented.sum() < 2:
            raise ValueError(f"only {oriented.sum()} image(s) could be oriented, need ≥ 2; "
                             f"dropped: {dropped}")
        imgs = np.flatnonzero(oriented)
        img_map = -np.ones(n, int)
        img_map[imgs] = np.arange(len(imgs))
        tie_used = np.unique(pt[use & ~is_ctrl])
        pt_map = -np.ones(max(m_all, 1), int)
        pt_map[tie_used] = np.arange(len(tie_used))
        p_pt = np.where(is_ctrl[use], pt[use], pt_map[pt[use].clip(0)])
        prob = BundleProblem(camera, img_map[img[use]], p_pt, uv[use], len(imgs), known, len(tie_used))
        R = np.stack([poses[i].R for i in imgs])
        t = np.stack([poses[i].t for i in imgs])
        # rounds that only find outliers need not converge as tightly as the last one
        R, t, X, r, Jp, Jx, w = solve(prob, R, t, X0[tie_used], loss, f_scale, max_iter=4,
                                       tol_mm=1e-3)
        for k, i in enumerate(imgs):
            poses[i] = Pose(R=R[k], t=t[k])
        X0[tie_used] = X
        e = np.linalg.norm(r, axis=1)
        sigma_robust = np.median(e) / np.sqrt(2 * np.log(2.0))    # Rayleigh median → σ
        if f_scale_px is None:
            # detection errors are heavy-tailed: the loss bends at 2 σ of the inliers
            f_scale = max(2.0 * sigma_robust, 0.02)
        bad = e > max(outlier_sigma * sigma_robust, 1.0)
        # judge each image on its inliers: a few gross outliers are rejected, not the image
        cnt = np.bincount(prob.img, minlength=len(imgs))
        n_bad = np.bincount(prob.img, bad, len(imgs))
        good_sq = np.bincount(prob.img, np.where(bad, 0.0, e * e), len(imgs))
        img_rms = np.sqrt(good_sq / np.maximum(cnt - n_bad, 1))
        diverged = (img_rms > max_image_rms_px) | (n_bad > 0.5 * cnt)
        if diverged.sum() > 0.5 * len(imgs):
            # most images at once is not one bad image but a bad model: report it, drop none
            high_rms = (f"high_rms: {int(diverged.sum())} of {len(imgs)} images have a reprojection "
                        f"RMS above {max_image_rms_px} px (median {np.median(img_rms):.2f} px): check "
                        "the camera file against these photos, the target layout and the cell")
            diverged[:] = False
        if not bad.any() and not diverged.any():
            break
        if round_ == max_rounds - 1:
            warnings.append(f"bundle: outlier rejection did not settle in {max_rounds} rounds")
            break
        for k in np.flatnonzero(diverged):
            dropped[int(imgs[k])] = (f"diverged: reprojection RMS {img_rms[k]:.2f} px over "
                                     f"{cnt[k] - n_bad[k]} inliers, {n_bad[k]} of {cnt[k]} "
                                     f"observations are outliers (limit {max_image_rms_px} px)")
            poses[imgs[k]] = None
        n_outliers += int(bad.sum())
        use[np.flatnonzero(use)[bad]] = False
    if high_rms:
        warnings.append(high_rms)
    if n_outliers:
        warnings.append(f"outliers: {n_outliers} in-air observation(s) rejected "
                        f"(> {outlier_sigma} σ and > 1 px)")
    # detection noise differs between markers (size, background, foreshortening): estimate a
    # variance per marker from its own residuals and weight by it, so that the covariance
    # describes each tie point by the scatter of its own observations
    tie_of = tie_used[prob.pt.clip(0)] if len(tie_used) else np.zeros(len(prob.pt), int)
    marker = np.where(prob.pt < 0, (-prob.pt - 1) // 4, len(ctrl_ids) + tie_of // 4)
    n_params = 3.0 * np.bincount(len(ctrl_ids) + tie_used // 4, minlength=len(ctrl_ids) + len(sticker_ids))
    q = marker_weights(r, w, marker, n_params) if per_marker_variance else None
    R, t, X, r, Jp, Jx, w = solve(prob, R, t, X, loss, f_scale, q=q, loss_hessian=True)
    for k, i in enumerate(imgs):
        poses[i] = Pose(R=R[k], t=t[k])
    sigma_sq, pose_sigma, tie_points, tie_sigma = covariance(
        prob, R, t, X, r, Jp, Jx, w, imgs, [tie_keys[j] for j in tie_used], q)
    seen = {tie_keys[j][0] for j in np.unique(pt[~is_ctrl])}
    unresolved = sorted(seen - {tie_keys[j][0] for j in tie_used})
    if unresolved:
        warnings.append(f"unresolved_stickers: {len(unresolved)} cell sticker(s) seen clear of the "
                        f"cell in fewer than 2 oriented images: {unresolved[:20]}"
                        + (" …" if len(unresolved) > 20 else ""))
    e2 = np.einsum("ij,ij->i", r, r)
    cnt = np.bincount(prob.img, minlength=len(imgs))
    img_rms = np.sqrt(np.bincount(prob.img, e2, len(imgs)) / np.maximum(cnt, 1))
    return BundleResult(
        poses=poses, dropped=dict(sorted(dropped.items())), tie_points=tie_points,
        tie_sigma=tie_sigma, image_rms_px={int(i): float(img_rms[k]) for k, i in enumerate(imgs)},
        rms_px=float(np.sqrt(e2.mean())), n_observations=int(len(r)),
        excluded_refracted=int((refracted & oriented[img]).sum()), warnings=tuple(warnings),
        pose_sigma=pose_sigma, sigma0_px=float(np.sqrt(sigma_sq)))
