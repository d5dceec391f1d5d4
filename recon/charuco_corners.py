"""ChArUco membrane corners in one image, from the refined corners of the markers round them.

Each inner chessboard corner touches two diagonal marker squares. The corner is predicted from
the homography of those two markers' eight refined corners, or of the one marker's four when
only one is seen (local only: the sheet is curved and refracted, so no global planar fit), and
refined as the crossing of the two chessboard edges through it, each fitted over both sides of
the corner (``recon.edge_fit``): as one smooth quadratic, or as two quadratics meeting at the
corner when an F-test says the edge is folded there (a shear band). A corner is dropped, and
counted in ``CornerStats``, when its two markers disagree about it, its neighbourhood is too
foreshortened for the edge windows (near the silhouette), an edge fit fails (occlusion), or one
half-edge fitted on its own misses the corner (a step in the sheet right next to it).

Board mm: x right, y down (OpenCV ``CharucoBoard``); pixels: OpenCV's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.edge_fit import (HW_MAX, HW_MIN, KINKED_QUAD, QUAD, Curves, basis, edge_points,
                            fit_curves, frame, intersect, reject_rough, sample_segments)
from recon.targets import TargetLayout

XC_NARROW_PX = 4.0           # X-corners with less white margin (px) get 1-px windows: only
                             # trusted where seen nearly square-on
FOLD_F = 10.0                # F statistic above which an X-corner's edge is fitted as folded
STEP_SIGMAS, STEP_MIN_PX = 5.0, 0.05   # a half-edge missing its X-corner by more is a step
REACH = 0.65                 # X-corner edges are sampled out to this fraction of a square


@dataclass(frozen=True)
class BoardGeometry:
    """The ChArUco sheet's geometry in board mm (x right, y down), OpenCV CharucoBoard order."""

    marker_ids: np.ndarray      # (Nm,) marker id of each board marker
    marker_mm: np.ndarray       # (Nm, 4, 2) marker corners
    corners_mm: np.ndarray      # (Nc, 2) inner chessboard corners; index = corner id
    diagonal: np.ndarray        # (Nc, 2) board-marker indices of the two marker squares at a corner
    dark_sign: np.ndarray       # (Nc, 2, 2) [edge x|y, half −|+]: side (±1 along the other axis)
    square_mm: float            #   of the black square next to that half-edge
    marker_size_mm: float


def board_geometry(layout: TargetLayout) -> BoardGeometry:
    """The geometry of the layout's ChArUco membrane sheet."""
    cs = layout.membrane_charuco
    board = cs.cv_charuco_board(layout.dictionary)
    marker_ids = np.asarray(board.getIds()).ravel().astype(int)
    marker_mm = np.asarray(board.getObjPoints(), float)[:, :, :2]
    corners_mm = np.asarray(board.getChessboardCorners(), float).reshape(-1, 3)[:, :2]
    s = float(cs.square_mm)
    centres = marker_mm.mean(1)
    dist = np.linalg.norm(corners_mm[:, None] - centres[None], axis=2)
    near = np.abs(dist - s / np.sqrt(2)) < 1e-3 * s
    if not np.all(near.sum(1) == 2):
        raise ValueError(f"ChArUco sheet {cs.squares_x}×{cs.squares_y}: an inner corner does not "
                         "touch exactly two marker squares")
    diagonal = np.argsort(~near, axis=1, kind="stable")[:, :2]

    def has_marker(p):  # (Nc, 2) points → is a marker centred there
        return (np.linalg.norm(p[:, None] - centres[None], axis=2) < 1e-3 * s).any(1)

    dark = np.zeros((len(corners_mm), 2, 2))
    for e, (along, other) in enumerate(((np.array([1.0, 0.0]), np.array([0.0, 1.0])),
                                        (np.array([0.0, 1.0]), np.array([1.0, 0.0])))):
        for h, sign in enumerate((-1.0, 1.0)):
            mid = corners_mm + sign * 0.5 * s * along
            white_plus = has_marker(mid + 0.5 * s * other)
            dark[:, e, h] = np.where(white_plus, -1.0, 1.0)
    return BoardGeometry(marker_ids, marker_mm, corners_mm, diagonal, dark, s, float(cs.marker_mm))


def _homographies(src, dst):
    """Batched DLT homographies src → dst: (K, P, 2) each, P ≥ 4, Hartley-normalised."""
    def norm(x):
        m = x.mean(1, keepdims=True)
        s = np.sqrt(2.0) / np.maximum(np.linalg.norm(x - m, axis=2).mean(1), 1e-12)
        T = np.zeros((len(x), 3, 3))
        T[:, 0, 0] = T[:, 1, 1] = s
        T[:, :2, 2] = -s[:, None] * m[:, 0]
        T[:, 2, 2] = 1.0
        return (x - m) * s[:, None, None], T

    xs, Ts = norm(src)
    xd, Td = norm(dst)
    K, P, _ = xs.shape
    one, zero = np.ones((K, P)), np.zeros((K, P))
    X, Y = xs[..., 0], xs[..., 1]
    u, v = xd[..., 0], xd[..., 1]
    r1 = np.stack([X, Y, one, zero, zero, zero, -u * X, -u * Y, -u], -1)
    r2 = np.stack([zero, zero, zero, X, Y, one, -v * X, -v * Y, -v], -1)
    A = np.concatenate([r1, r2], 1)
    h = np.linalg.svd(A)[2][:, -1].reshape(K, 3, 3)
    Hm = np.linalg.inv(Td) @ h @ Ts
    return Hm / Hm[:, 2:3, 2:3]


def _apply(Hm, x):
    """Homographies (K, 3, 3) applied to points (K, ..., 2)."""
    shp = x.shape
    xx = x.reshape(len(x), -1, 2)
    p = np.einsum("kij,knj->kni", Hm[:, :, :2], xx) + Hm[:, None, :, 2]
    return (p[..., :2] / p[..., 2:3]).reshape(shp)


def _jacobian(Hm, x):
    """d(px)/d(mm) of homographies (K, 3, 3) at points (K, 2)."""
    p = np.einsum("kij,kj->ki", Hm[:, :, :2], x) + Hm[:, :, 2]
    uv = p[:, :2] / p[:, 2:3]
    return (Hm[:, :2, :2] - uv[:, :, None] * Hm[:, None, 2, :2]) / p[:, 2, None, None]


@dataclass(frozen=True)
class CornerStats:
    """What happened to the board corners of one image."""

    predicted: int        # corners with at least one of their two diagonal markers detected
    unreliable: int       # dropped: the local prediction is not trustworthy
    failed: int = 0       # dropped: the edge-crossing refinement failed (occluded, blurred)
    stepped: int = 0      # dropped: an edge steps right next to the corner (shear band)
    folded: int = 0       # kept, with an edge folded at the corner
    single: int = 0       # kept, predicted from one marker (the other not detected)


def refine_charuco_corners(img: np.ndarray, board: BoardGeometry, markers: dict[int, np.ndarray]):
    """Board corner ids and sub-pixel points from the refined corners of the membrane markers.

    Returns (ids (K,), points (K, 2), CornerStats)."""
    index = {int(i): k for k, i in enumerate(board.marker_ids)}
    have = np.zeros(len(board.marker_ids), bool)
    det = np.full((len(board.marker_ids), 4, 2), np.nan)
    for i, c in markers.items():
        k = index.get(int(i))
        if k is not None:
            have[k] = True
            det[k] = c
    n_have = have[board.diagonal].sum(1)
    cand = np.nonzero(n_have > 0)[0]
    if len(cand) == 0:
        return np.zeros(0, int), np.zeros((0, 2)), CornerStats(0, 0, 0)
    cmm = board.corners_mm[cand]
    ia, ib = board.diagonal[cand, 0], board.diagonal[cand, 1]
    # each marker alone, and (where both are seen) the pair, predict the corner
    Ha = _homographies(board.marker_mm[ia], np.where(have[ia][:, None, None], det[ia], 0.0))
    Hb = _homographies(board.marker_mm[ib], np.where(have[ib][:, None, None], det[ib], 0.0))
    pair = n_have[cand] == 2
    Hm = np.where(have[ia][:, None, None], Ha, Hb)
    if pair.any():
        src = np.concatenate([board.marker_mm[ia[pair]], board.marker_mm[ib[pair]]], 1)
        Hm[pair] = _homographies(src, np.concatenate([det[ia[pair]], det[ib[pair]]], 1))
    p0 = _apply(Hm, cmm)
    J = _jacobian(Hm, cmm)
    sv = np.linalg.svd(J, compute_uv=False)            # px per mm, (K, 2) descending
    pa, pb = _apply(Ha, cmm), _apply(Hb, cmm)
    disagree = np.where(pair, np.maximum(np.linalg.norm(pa - p0, axis=1),
                                         np.linalg.norm(pb - p0, axis=1)), 0.0)
    s, mk = board.square_mm, board.marker_size_mm
    margin_px = 0.5 * (s - mk) * sv[:, 1]
    # one-pixel windows only where the corner is seen nearly square-on (low resolution)
    narrow = margin_px < XC_NARROW_PX
    reliable = ((margin_px >= HW_MIN + 2.0)
                & (sv[:, 1] >= np.where(narrow, 0.75, 0.25) * sv[:, 0])
                & (disagree <= 0.15 * s * sv[:, 1]) & np.isfinite(p0).all(1))
    n_unreliable = int((~reliable).sum())
    cand, Hm, p0, J, sv, margin_px = (x[reliable] for x in (cand, Hm, p0, J, sv, margin_px))
    cmm = board.corners_mm[cand]
    pair = pair[reliable]
    K = len(cand)
    if K == 0:
        return np.zeros(0, int), np.zeros((0, 2)), CornerStats(len(reliable), n_unreliable, 0)
    hw = np.clip(np.floor(margin_px - 2.0), HW_MIN, HW_MAX).astype(np.int64)
    e_axes = np.eye(2)
    # half-edges: index (k, e, h) → k*4 + e*2 + h, from the corner outwards
    ends = cmm[:, None, None, :] + (np.array([-1.0, 1.0])[None, None, :, None] * REACH * s
                                    * e_axes[None, :, None, :])
    b = _apply(Hm, ends).reshape(-1, 2)
    a = np.repeat(p0, 4, 0)
    full = _apply(Hm, cmm[:, None, None, :] + np.array([-1.0, 1.0])[None, None, :, None] * s
                  * e_axes[None, :, None, :])      # (K, 2, 2, 2) whole edges, for their chords
    tx = full[:, 0, 1] - full[:, 0, 0]
    ty = full[:, 1, 1] - full[:, 1, 0]
    hw4 = np.repeat(hw, 4)
    crossing = np.repeat(np.stack([ty, tx], 1), 2, 1).reshape(-1, 2)   # the other edge's chord
    seg, horiz, st, c0 = sample_segments(a, b, hw4, [(a, crossing)], skip_b=hw4 + 1.0,
                                         max_samples=24)
    # the dark square's side of each half-edge, in pixels
    other = e_axes[::-1]                                  # edge x → other axis y, and vice versa
    dark_mm = board.dark_sign[cand][..., None] * other[None, :, None, :]   # (K, 2, 2, 2)
    dark_px = np.einsum("kij,kehj->kehi", J, dark_mm).reshape(-1, 2)
    ac = np.where(horiz, 1, 0)
    dark_high = dark_px[seg, ac] > 0
    pts, ok = edge_points(img, horiz, st, c0, dark_high, seg, 4 * K, hw4[seg])
    # one curve per edge through both halves: smooth, or folded at the corner (a shear band
    # through the corner bends the edges there) when the data demand it
    t_full = np.stack([tx, ty], 1).reshape(-1, 2)
    t_hat, n_hat, length = frame(np.zeros_like(t_full), t_full)
    origin = np.repeat(p0, 2, 0)
    scale = 0.5 * length
    pk, gk = pts[ok], seg[ok] // 2
    smooth, rms_s, rss_s, cnt, good_s, _ = fit_curves(pk, gk, 2 * K, origin, t_hat, n_hat, scale,
                                                      np.full(2 * K, QUAD))
    p = intersect(p0, smooth.take(slice(0, None, 2)), smooth.take(slice(1, None, 2)))
    q = np.where(np.isfinite(p), p, p0)
    split = np.einsum("ij,ij->i", np.repeat(q, 2, 0) - origin, t_hat) / scale
    kinked, rms_k, rss_k, _, good_k, _ = fit_curves(pk, gk, 2 * K, origin, t_hat, n_hat, scale,
                                                    np.full(2 * K, KINKED_QUAD), split)
    # F-test for the two (or four) extra parameters of the fold
    f_stat = (rss_s - rss_k) / 2.0 / np.maximum(rss_k / np.maximum(cnt - 5, 1), 1e-12)
    use_k = good_k & (~good_s | (f_stat > FOLD_F))
    curves = Curves(*(np.where(use_k[:, None] if xs.ndim == 2 else use_k, xk, xs)
                      for xk, xs in zip((kinked.origin, kinked.t_hat, kinked.n_hat,
                                         kinked.scale, kinked.split, kinked.coef),
                                        (smooth.origin, smooth.t_hat, smooth.n_hat,
                                         smooth.scale, smooth.split, smooth.coef))))
    good = good_s | good_k
    rms = np.where(use_k, rms_k, rms_s)
    good = reject_rough(good, rms)
    p = intersect(q, curves.take(slice(0, None, 2)), curves.take(slice(1, None, 2)))
    half_cnt = np.bincount(seg[ok], None, 4 * K).reshape(K, 2, 2)
    fine = good[0::2] & good[1::2] & (half_cnt >= 3).all((1, 2)) & np.isfinite(p).all(1)
    fine &= np.linalg.norm(p - p0, axis=1) <= np.maximum(2.0, 0.1 * s * sv[:, 1])
    n_failed = int((~fine).sum())
    # each half-edge on its own must pass through the corner: a step in an edge right next to
    # the corner (a shear band) is invisible to the whole-edge fits above
    ht, hn, hl = frame(a, b)
    halves, _, _, _, good_h, cov_h = fit_curves(pts[ok], seg[ok], 4 * K, a, ht, hn, hl,
                                                np.full(4 * K, QUAD))
    pq = np.where(np.isfinite(p), p, p0)
    f_h, _ = halves.residual(np.repeat(pq, 4, 0))
    u_h = np.einsum("ij,ij->i", np.repeat(pq, 4, 0) - a, ht) / hl
    phi = basis(u_h)
    sd_h = np.sqrt(np.einsum("gi,gij,gj->g", phi, cov_h, phi))
    off = (np.abs(f_h) > np.maximum(STEP_SIGMAS * sd_h, STEP_MIN_PX)) & good_h
    stepped = off.reshape(K, 4).any(1) & fine
    fine &= ~stepped
    stats = CornerStats(len(reliable), n_unreliable, n_failed, int(stepped.sum()),
                        int((use_k.reshape(K, 2).any(1) & fine).sum()), int((fine & ~pair).sum()))
    return cand[fine].astype(int), p[fine], stats
