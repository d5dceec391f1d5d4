"""First poses and tie points for the bundle adjustment, from the in-air observations.

Each image's pose comes from its control markers by PnP (RANSAC first: markers seen through the
cell are refracted and are outliers); the line-of-sight test then marks every refracted in-air
observation. A tie point's first guess is where its rays first meet the nominal outer wall (the
median over its rays is robust to far-side views), then the triangulation of its clear rays. An
image with too few control markers is resected on the triangulated cell stickers, or dropped
with a reason. Units: mm, px.
"""
from __future__ import annotations

import cv2
import numpy as np

from recon.bundle_solver import segments, sum_by
from recon.camera import CameraModel, Pose
from recon.in_air import CellCrossing, InAirObservations
from recon.rig import CellNominal


def pnp(camera: CameraModel, obj, uv, threshold_px):
    """Pose from 3D–2D correspondences: SQPnP + LM on all of them if every residual is below
    ``threshold_px``, else SQPnP inside RANSAC and LM on the inliers. None if it fails."""
    obj = np.ascontiguousarray(obj, np.float64)
    uv = np.ascontiguousarray(uv, np.float64)
    K, dist = camera.K, camera.dist

    def refined(rvec, tvec, sel):
        rvec, tvec = cv2.solvePnPRefineLM(obj[sel], uv[sel], K, dist, rvec, tvec)
        pose = Pose(R=cv2.Rodrigues(rvec)[0], t=tvec.ravel())
        if np.any((obj @ pose.R.T + pose.t)[:, 2] <= 0):
            return None, np.inf
        return pose, np.linalg.norm(pose.project(camera, obj[sel]) - uv[sel], axis=1).max()

    ok, rvec, tvec = cv2.solvePnP(obj, uv, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if ok:
        pose, worst = refined(rvec, tvec, slice(None))
        if worst < threshold_px:
            return pose
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, uv, K, dist, iterationsCount=200,
                                             reprojectionError=threshold_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    return refined(rvec, tvec, inl.ravel())[0]


def triangulate_rays(R, C, rays_img, rays_pt, xn, m):
    """Least-squares intersection of rays (the linear ray-distance form); (m, 3) points and
    the smallest eigenvalue of each point's mean (I − r rᵀ), a measure of the ray spread."""
    d = np.einsum("nji,nj->ni", R[rays_img], np.column_stack([xn, np.ones(len(xn))]))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    order, starts = segments(rays_pt, m)
    A = sum_by(P, order, starts, m)
    b = sum_by(np.einsum("nij,nj->ni", P, C[rays_img]), order, starts, m)
    cnt = np.bincount(rays_pt, minlength=m).astype(float)
    spread = np.full(m, 0.0)
    ok = cnt >= 2
    spread[ok] = np.linalg.eigvalsh(A[ok] / cnt[ok, None, None])[:, 0]
    X = np.full((m, 3), np.nan)
    good = ok & (spread > 1e-4)
    X[good] = np.linalg.solve(A[good], b[good][:, :, None])[:, :, 0]
    return X, spread


def wall_guess(poses, rays_img, rays_pt, norm_xy, cell: CellNominal, m):
    """Per tie point, the median of where its rays first meet the nominal outer wall: a far-side
    view (through the cell) lands on the near wall, far from the others, and the median ignores it."""
    Rs = np.stack([p.R if p is not None else np.eye(3) for p in poses])
    Cs = np.stack([p.centre if p is not None else np.zeros(3) for p in poses])
    d = np.einsum("nji,nj->ni", Rs[rays_img], np.column_stack([norm_xy, np.ones(len(norm_xy))]))
    o = Cs[rays_img] - np.array([*cell.axis_xy_mm, 0.0])
    a = np.einsum("ij,ij->i", d[:, :2], d[:, :2])
    b = np.einsum("ij,ij->i", o[:, :2], d[:, :2])
    c = np.einsum("ij,ij->i", o[:, :2], o[:, :2]) - cell.outer_radius_mm ** 2
    disc = b * b - a * c
    s = (-b - np.sqrt(np.where(disc > 0, disc, np.nan))) / a
    hit = Cs[rays_img] + s[:, None] * d
    ok = np.isfinite(s)
    hit, pts = hit[ok], rays_pt[ok]
    out = np.full((m, 3), np.nan)
    cnt = np.bincount(pts, minlength=m)
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    has = cnt > 0
    for k in range(3):     # per-point (lower) median of each coordinate
        order = np.lexsort((hit[:, k], pts))
        out[has, k] = hit[order, k][(starts + (cnt - 1) // 2)[has]]
    return out


def initial_orientation(camera: CameraModel, obs: InAirObservations, n_images: int,
                        cell: CellNominal, crosses: CellCrossing, min_control_markers: int,
                        warnings: list):
    """Poses of the images (None: not oriented), {image: why dropped}, the refracted
    observations' mask, each observation's 3D point (tie points: the current guess; NaN where
    unknown) and the tie points' first coordinates (m × 3, NaN where unresolved)."""
    img, pt, uv, known = obs.img, obs.pt, obs.uv, obs.known
    n = n_images
    m_all = len(obs.tie_keys)
    is_ctrl = pt < 0
    xyz = np.zeros((len(pt), 3))            # each observation's 3D point (tie: current guess)
    xyz[is_ctrl] = known[-pt[is_ctrl] - 1]
    xn, yn = camera.pixel_to_normalized(uv[:, 0], uv[:, 1])
    norm_xy = np.column_stack([xn, yn])

    threshold = 2.0 + 1e-3 * np.hypot(camera.width, camera.height)   # RANSAC, px
    poses: list[Pose | None] = [None] * n
    dropped: dict[int, str] = {}
    refracted = np.zeros(len(pt), bool)

    bounds = np.searchsorted(img, np.arange(n + 1))     # observations are grouped by image

    def mark_refracted(i, which):
        s = slice(bounds[i], bounds[i + 1])
        rows = which[s] & np.isfinite(xyz[s]).all(axis=1)
        refracted[s][rows] = crosses(poses[i].centre, xyz[s][rows])
        quad = refracted[s].reshape(-1, 4)      # a marker is detected as a whole: any corner
        quad[:] = quad.any(axis=1, keepdims=True)

    # ---- per-image poses from the control markers (RANSAC first: refracted ones are outliers) ----
    for i in range(n):
        sel = np.zeros(len(pt), bool)
        sel[bounds[i]:bounds[i + 1]] = is_ctrl[bounds[i]:bounds[i + 1]]
        if sel.sum() // 4 < min_control_markers:
            continue
        pose = pnp(camera, xyz[sel], uv[sel], threshold)
        if pose is None:
            continue
        poses[i] = pose
        mark_refracted(i, is_ctrl)
        clear = sel & ~refracted
        if clear.sum() < sel.sum() and clear.sum() // 4 >= min_control_markers:
            poses[i] = pnp(camera, xyz[clear], uv[clear], threshold) or pose
            mark_refracted(i, is_ctrl)
    if not any(p is not None for p in poses):
        raise ValueError(f"no image sees ≥ {min_control_markers} control markers (ids "
                         f"{int(obs.ctrl_ids[0])}–{int(obs.ctrl_ids[-1])}): the frame cannot be "
                         "fixed; check that the control posts are in view and in the target layout")

    def triangulate():
        oriented = np.array([p is not None for p in poses])
        sel = ~is_ctrl & oriented[img] & ~refracted
        Rs = np.stack([p.R if p is not None else np.eye(3) for p in poses])
        Cs = np.stack([p.centre if p is not None else np.zeros(3) for p in poses])
        X, _ = triangulate_rays(Rs, Cs, img[sel], pt[sel], norm_xy[sel], m_all)
        xyz[~is_ctrl] = X[pt[~is_ctrl]]
        return X

    def tie_lines_of_sight():
        for i in range(n):
            if poses[i] is not None:
                mark_refracted(i, ~is_ctrl)

    # ---- tie points: a first guess where each ray meets the nominal wall (robust to far-side
    # views), the line-of-sight test, then triangulation; then resection of images without control
    X0 = np.zeros((0, 3))
    if m_all:
        oriented = np.array([p is not None for p in poses])
        sel = ~is_ctrl & oriented[img]
        xyz[~is_ctrl] = np.nan
        xyz[~is_ctrl] = wall_guess(poses, img[sel], pt[sel], norm_xy[sel], cell, m_all)[pt[~is_ctrl]]
        tie_lines_of_sight()
        for _ in range(2):
            X0 = triangulate()
            tie_lines_of_sight()
        X0 = triangulate()
    for i in range(n):
        if poses[i] is not None:
            continue
        n_ctrl = ((img == i) & is_ctrl).sum() // 4
        sel = (img == i) & np.isfinite(xyz).all(axis=1)
        n_tie = (sel & ~is_ctrl).sum() // 4
        if n_tie < min_control_markers:
            why = (f"too few control points: {n_ctrl} control marker(s) (need {min_control_markers})"
                   if n_ctrl < min_control_markers else
                   f"its {n_ctrl} control markers fit no single pose (PnP + RANSAC failed)")
            dropped[i] = f"{why}, and {n_tie} triangulated cell sticker(s) for resection"
            continue
        pose = pnp(camera, xyz[sel], uv[sel], threshold)
        if pose is None:
            dropped[i] = "resection on the cell stickers failed (RANSAC found no consistent pose)"
            continue
        poses[i] = pose
        mark_refracted(i, np.ones(len(pt), bool))
        warnings.append(f"resected: image {i} sees {n_ctrl} control marker(s); oriented on "
                        f"{n_tie} cell stickers")
    if m_all:
        X0 = triangulate()
        tie_lines_of_sight()
    return poses, dropped, refracted, xyz, X0
