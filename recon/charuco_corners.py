"""ChArUco membrane corners in one image, from the refined corners of the markers round them.

Each inner chessboard corner touches two diagonal marker squares. The corner is predicted by a
local map of those two markers' eight refined corners — a quadratic polynomial, which follows
the curved, refracted sheet (a homography through them misses by 2–5 px at full resolution;
``recon.local_maps``) — or by the homography of the one marker's four when only one is seen
(no global planar fit), and refined as the crossing of the two chessboard edges through it, each
fitted over both sides of the corner (``recon.edge_fit``): as one smooth quadratic, or as two
quadratics meeting at the corner when an F-test says the edge is folded there (a shear band). A
corner is dropped, and counted in ``CornerStats``, when its two markers disagree about it, its
neighbourhood is too foreshortened for the edge windows (near the silhouette), an edge fit fails
(occlusion), or one half-edge fitted on its own misses the corner (a step in the sheet right
next to it).

Next to a shear band the markers round a corner are often lost (their edges bend) and the long
edge windows straddle the band. A corner not kept so is tried again: predicted from the already
measured X-corners round it (a local quadratic through ≥ 7 of its 8 neighbours, a homography
through 5 or 6) where they are there, else from its markers, and refined with edge windows
reaching only ``SHORT_REACH`` and ``SHORTER_REACH`` of a square; kept only where both pass every
test above and agree within ``REACH_AGREE_PX`` (an edge that bends within the reach moves the
two crossings apart).

Board mm: x right, y down (OpenCV ``CharucoBoard``); pixels: OpenCV's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.edge_fit import (HW_MAX, HW_MIN, KINKED_QUAD, QUAD, Curves, basis, edge_points,
                            fit_curves, frame, intersect, reject_rough, sample_segments)
from recon.local_maps import LocalMaps, apply_homographies, homographies
from recon.targets import TargetLayout

XC_NARROW_PX = 4.0           # X-corners with less white margin (px) get 1-px windows: only
                             # trusted where seen nearly square-on
FOLD_F = 10.0                # F statistic above which an X-corner's edge is fitted as folded
STEP_SIGMAS, STEP_MIN_PX = 5.0, 0.05   # a half-edge missing its X-corner by more is a step
# X-corner edges are sampled out to REACH of a square. A corner found more than RECENTRE_PX from
# its prediction is measured again with its windows centred on it (a prediction 2 px off, as a
# single marker's homography gives at full resolution, misplaces the windows' exclusion round
# the crossing: 0.1–0.2 px errors), and one that fails that second pass goes to the retry.
# Against the Fermat projection of the truth (X-corner RMS per sighting over the corners both
# versions keep; 6–15 images a set), from REACH 0.65 and one pass: full resolution (JPEG) 0.039
# → 0.017 px, half 0.029 → 0.018, quarter 0.017 → 0.016 and 0.033 → 0.025 (the unseen sheet).
# REACH 0.4 alone made full resolution worse (0.064 px); the second pass alone helped only full
# and half resolution (0.036, 0.029); keeping the first pass where the second failed: 0.027 at
# full resolution.
REACH = 0.4
RECENTRE_PX = 0.3
SHORT_REACH, SHORTER_REACH = 0.3, 0.2   # the retry's two reaches (fractions of a square)
REACH_AGREE_PX = 0.03        # the retry's two crossings must agree within this (px)
NEIGHBOURS_MIN = 5           # measured neighbours (of 8) for a prediction from X-corners
NEIGHBOURS_QUAD = 7          # … for a quadratic one (else a homography)
RETRY_ROUNDS = 3             # retry rounds, each from the neighbours found so far: a chain of
                             # corners along a band needs them (test_recon_detect); on rendered
                             # sets rounds 2–3 find 0–2 corners per image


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
    neighbours: np.ndarray      # (Nc, 8) ids of the corners one square away (incl. diagonally), −1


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
    dc = np.linalg.norm(corners_mm[:, None] - corners_mm[None], axis=2)
    near8 = (dc > 0.5 * s) & (dc < 1.5 * s)
    neighbours = np.full((len(corners_mm), 8), -1)
    for k, row in enumerate(near8):
        nb = np.nonzero(row)[0]
        neighbours[k, :len(nb)] = nb
    return BoardGeometry(marker_ids, marker_mm, corners_mm, diagonal, dark, s, float(cs.marker_mm),
                         neighbours)


@dataclass(frozen=True)
class CornerStats:
    """What happened to the board corners of one image (the drop counts are of corners lost for
    good: a corner the retry recovers counts as ``retried`` only)."""

    predicted: int        # corners with at least one of their two diagonal markers detected
    unreliable: int       # dropped: the local prediction is not trustworthy
    failed: int = 0       # dropped: the edge-crossing refinement failed (occluded, blurred)
    stepped: int = 0      # dropped: an edge steps right next to the corner (shear band)
    folded: int = 0       # kept, with an edge folded at the corner
    single: int = 0       # kept, predicted from one marker (the other not detected)
    retried: int = 0      # kept by the short-reach retry (next to a shear band)


def _marker_predictions(board: BoardGeometry, markers: dict[int, np.ndarray]):
    """Corners next to a detected marker, with the local map (board mm → px) of their two
    diagonal markers (quadratic) or of the one seen (homography), and whether that prediction
    can be trusted.

    Returns (cand (K,), LocalMaps (K), pair (K,), agree (K,))."""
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
        return cand, LocalMaps.identity(0), np.zeros(0, bool), np.zeros(0, bool)
    cmm = board.corners_mm[cand]
    ia, ib = board.diagonal[cand, 0], board.diagonal[cand, 1]
    # each marker alone (one homography per marker seen) and, where both are seen, the pair (a
    # quadratic through their 8 corners: it follows the sheet's bow) predict the corner
    H_one = np.tile(np.eye(3), (len(board.marker_ids), 1, 1))
    H_one[have] = homographies(board.marker_mm[have], det[have])
    Ha, Hb = H_one[ia], H_one[ib]
    pair = n_have[cand] == 2
    Hm = LocalMaps.from_homographies(np.where(have[ia][:, None, None], Ha, Hb))
    if pair.any():
        src = np.concatenate([board.marker_mm[ia[pair]], board.marker_mm[ib[pair]]], 1)
        dst = np.concatenate([det[ia[pair]], det[ib[pair]]], 1)
        Hm = Hm.put(np.nonzero(pair)[0], LocalMaps.fit(src, dst, quad=np.ones(pair.sum(), bool)))
    p0 = Hm.apply(cmm)
    sv = np.linalg.svd(Hm.jacobian(cmm), compute_uv=False)
    pa, pb = apply_homographies(Ha, cmm), apply_homographies(Hb, cmm)
    disagree = np.where(pair, np.maximum(np.linalg.norm(pa - p0, axis=1),
                                         np.linalg.norm(pb - p0, axis=1)), 0.0)
    return cand, Hm, pair, disagree <= 0.15 * board.square_mm * sv[:, 1]


def _neighbour_predictions(board: BoardGeometry, found_ids, found_pts, todo):
    """Local maps (board mm → px) through the measured X-corners round each corner of ``todo``
    where ≥ NEIGHBOURS_MIN of its 8 neighbours were measured and fit one within 0.15 of a
    square: quadratic where ≥ NEIGHBOURS_QUAD were, else a homography. Returns (which of todo (T,),
    LocalMaps (T))."""
    pos = np.full((len(board.corners_mm) + 1, 2), np.nan)      # row −1: no neighbour
    pos[found_ids] = found_pts
    nb = board.neighbours[todo]
    w = np.isfinite(pos[nb]).all(2)
    use = w.sum(1) >= NEIGHBOURS_MIN
    maps = LocalMaps.identity(len(todo))
    if use.any():
        src = board.corners_mm[np.where(w, nb, 0)[use]]
        dst = np.where(w[use][..., None], pos[nb[use]], 0.0)
        Mn = LocalMaps.fit(src, dst, w[use], quad=w[use].sum(1) >= NEIGHBOURS_QUAD)
        res = np.where(w[use], np.linalg.norm(Mn.apply(src) - dst, axis=2), 0.0).max(1)
        sv = np.linalg.svd(Mn.jacobian(board.corners_mm[todo[use]]), compute_uv=False)
        fit = res <= 0.15 * board.square_mm * sv[:, 1]
        maps = maps.put(np.nonzero(use)[0], Mn)
        use[use] = fit
    return use, maps


def refine_charuco_corners(img: np.ndarray, board: BoardGeometry, markers: dict[int, np.ndarray]):
    """Board corner ids and sub-pixel points from the refined corners of the membrane markers.

    Returns (ids (K,), points (K, 2), CornerStats)."""
    cand, Hm, pair, agree = _marker_predictions(board, markers)
    if len(cand) == 0:
        return np.zeros(0, int), np.zeros((0, 2)), CornerStats(0, 0, 0)
    r1 = _recentred(img, board, cand, Hm, agree, _refine(img, board, cand, Hm, REACH, agree))
    keep = r1.fine
    slot = np.full(len(board.corners_mm), -1)
    slot[cand] = np.arange(len(cand))
    ids, pts = list(cand[keep]), list(r1.p[keep])
    tried = np.zeros(len(board.corners_mm), int)         # measured neighbours at the last try
    for _ in range(RETRY_ROUNDS):
        # every corner not kept that its measured neighbours (more of them than at its last
        # try) or, at first, its trusted markers predict
        done = np.zeros(len(board.corners_mm) + 1, bool)
        done[ids] = True
        n_nb = done[board.neighbours].sum(1)
        first = np.zeros(len(board.corners_mm), bool)
        first[cand[agree]] = tried[cand[agree]] == 0
        todo = np.nonzero(~done[:-1] & ((n_nb > tried) | first))[0]
        by_nb, Hn = _neighbour_predictions(board, np.array(ids, int), np.array(pts), todo)
        j = slot[todo]
        by_mk = ~by_nb & (j >= 0) & first[todo]
        Hn = Hn.put(np.nonzero(by_mk)[0], Hm.take(j[by_mk]))
        tried[todo] = np.maximum(n_nb[todo], 1)
        todo, Hn = todo[by_nb | by_mk], Hn.take(by_nb | by_mk)
        if len(todo) == 0:
            break
        back, p = _retry(img, board, todo, Hn, r1.rms_median)
        if not back.any():
            break
        ids += list(todo[back])
        pts += list(p[back])
    ids, pts = np.array(ids, int), np.array(pts).reshape(-1, 2)
    lost = np.ones(len(cand), bool)
    lost[slot[ids[slot[ids] >= 0]]] = False
    stats = CornerStats(len(cand), int((lost & ~r1.reliable).sum()),
                        int((lost & r1.reliable & ~r1.fine_fit).sum()),
                        int((lost & r1.stepped).sum()), int((r1.folded & keep).sum()),
                        int((keep & ~pair).sum()), int(len(ids) - keep.sum()))
    order = np.argsort(ids, kind="stable")
    return ids[order], pts[order], stats


def _recentred(img, board, cand, Hm, agree, r1):
    """``r1`` with the corners found more than RECENTRE_PX from their prediction measured again,
    their windows centred on the crossing found: kept where the second pass passes too and stays
    within 0.5 px of the first, else not kept (the retry's short reaches recover nearly all)
    and counted as the second pass failed (or stepped)."""
    off = np.linalg.norm(r1.p - Hm.apply(board.corners_mm[cand]), axis=1)
    rows = np.nonzero(r1.fine & (off > RECENTRE_PX))[0]
    if len(rows) == 0:
        return r1
    sel = np.zeros(len(cand), bool)
    sel[rows] = True
    Hr = Hm.take(sel)
    Hr = Hr.shifted(r1.p[rows] - Hr.apply(board.corners_mm[cand[rows]]))
    r2 = _refine(img, board, cand[rows], Hr, REACH, agree[rows], r1.rms_median)
    again = r2.fine & (np.linalg.norm(r2.p - r1.p[rows], axis=1) < 0.5)
    p, fine_fit, stepped, fine, folded = (x.copy() for x in (r1.p, r1.fine_fit, r1.stepped,
                                                             r1.fine, r1.folded))
    p[rows[again]] = r2.p[again]
    folded[rows] = r2.folded
    fine[rows[~again]] = False
    stepped[rows] = r2.stepped
    fine_fit[rows[~again]] = r2.stepped[~again]      # a step counts as a step, else as failed
    return _Refined(p, r1.reliable, fine_fit, stepped, fine, folded, r1.near, r1.rms_median)


def _retry(img, board, cand, Hm, rms_median):
    """Short-reach refinement: one pass to move each prediction onto the crossing found, then
    the two reaches from there, kept where both pass and agree. Returns (kept (K,), points)."""
    ok = np.ones(len(cand), bool)
    r0 = _refine(img, board, cand, Hm, SHORT_REACH, ok, rms_median)
    Hs = Hm.shifted(np.where(r0.near[:, None], r0.p - Hm.apply(board.corners_mm[cand]), 0.0))
    K = len(cand)
    reach = np.repeat([SHORT_REACH, SHORTER_REACH], K)      # both reaches in one pass
    ab = _refine(img, board, np.tile(cand, 2), Hs.tile(2), reach, np.tile(ok, 2), rms_median)
    pa, pb = ab.p[:K], ab.p[K:]
    return ab.fine[:K] & ab.fine[K:] & (np.linalg.norm(pa - pb, axis=1) <= REACH_AGREE_PX), pa


@dataclass(frozen=True)
class _Refined:
    p: np.ndarray           # (K, 2) crossings (NaN where not reliable)
    reliable: np.ndarray    # (K,) the prediction passed the foreshortening tests
    fine_fit: np.ndarray    # (K,) the edge fits and the crossing passed
    stepped: np.ndarray     # (K,) dropped: a half-edge misses the crossing
    fine: np.ndarray        # (K,) kept
    folded: np.ndarray      # (K,) an edge fitted as folded
    near: np.ndarray        # (K,) a crossing was found near enough the prediction
    rms_median: float       # median rms of the good edge fits (px; NaN if none)


def _refine(img, board: BoardGeometry, cand, Hm, reach, agree, rms_median=None):
    """The crossings of the two chessboard edges at corners ``cand``, predicted by the local maps
    Hm (``LocalMaps``, board mm → px), edges sampled out to ``reach`` of a square (one, or (K,) each).
    ``agree``: the prediction's own consistency test; ``rms_median``: the edge-roughness
    reference (default: these edges')."""
    K0 = len(cand)
    reach = np.broadcast_to(np.asarray(reach, float), (K0,))
    cmm = board.corners_mm[cand]
    p0 = Hm.apply(cmm)
    J = Hm.jacobian(cmm)
    sv = np.linalg.svd(J, compute_uv=False)            # px per mm, (K, 2) descending
    s, mk = board.square_mm, board.marker_size_mm
    margin_px = 0.5 * (s - mk) * sv[:, 1]
    # one-pixel windows only where the corner is seen nearly square-on (low resolution)
    narrow = margin_px < XC_NARROW_PX
    reliable = ((margin_px >= HW_MIN + 2.0)
                & (sv[:, 1] >= np.where(narrow, 0.75, 0.25) * sv[:, 0])
                & agree & np.isfinite(p0).all(1))
    out_p = np.full((K0, 2), np.nan)
    flags = [np.zeros(K0, bool) for _ in range(5)]
    if not reliable.any():
        return _Refined(out_p, reliable, *flags, np.nan)
    idx = np.nonzero(reliable)[0]
    Hm = Hm.take(reliable)
    p0, J, sv, margin_px, reach = (x[reliable] for x in (p0, J, sv, margin_px, reach))
    cmm = cmm[reliable]
    K = len(idx)
    hw = np.clip(np.floor(margin_px - 2.0), HW_MIN, HW_MAX).astype(np.int64)
    e_axes = np.eye(2)
    # half-edges: index (k, e, h) → k*4 + e*2 + h, from the corner outwards
    ends = cmm[:, None, None, :] + (np.array([-1.0, 1.0])[None, None, :, None]
                                    * reach[:, None, None, None] * s * e_axes[None, :, None, :])
    b = Hm.apply(ends).reshape(-1, 2)
    a = np.repeat(p0, 4, 0)
    full = Hm.apply(cmm[:, None, None, :] + np.array([-1.0, 1.0])[None, None, :, None] * s
                  * e_axes[None, :, None, :])      # (K, 2, 2, 2) whole edges, for their chords
    tx = full[:, 0, 1] - full[:, 0, 0]
    ty = full[:, 1, 1] - full[:, 1, 0]
    hw4 = np.repeat(hw, 4)
    crossing = np.repeat(np.stack([ty, tx], 1), 2, 1).reshape(-1, 2)   # the other edge's chord
    seg, horiz, st, c0 = sample_segments(a, b, hw4, [(a, crossing)], skip_b=hw4 + 1.0,
                                         max_samples=24)
    # the dark square's side of each half-edge, in pixels
    other = e_axes[::-1]                                  # edge x → other axis y, and vice versa
    dark_mm = board.dark_sign[cand[idx]][..., None] * other[None, :, None, :]   # (K, 2, 2, 2)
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
    if rms_median is None:
        rms_median = float(np.median(rms[good])) if good.any() else np.nan
    good = reject_rough(good, rms, rms_median)
    p = intersect(q, curves.take(slice(0, None, 2)), curves.take(slice(1, None, 2)))
    half_cnt = np.bincount(seg[ok], None, 4 * K).reshape(K, 2, 2)
    fine = good[0::2] & good[1::2] & (half_cnt >= 3).all((1, 2)) & np.isfinite(p).all(1)
    near = np.linalg.norm(p - p0, axis=1) <= np.maximum(2.0, 0.1 * s * sv[:, 1])
    fine &= near
    fine_fit = fine.copy()
    # each half-edge on its own must pass through the corner: a step in an edge right next to
    # the corner (a shear band) is invisible to the whole-edge fits above
    ht, hn, hl = frame(a, b)
    halves, _, _, _, good_h, cov_h = fit_curves(pts[ok], seg[ok], 4 * K, a, ht, hn, hl,
                                                np.full(4 * K, QUAD), with_cov=True)
    pq = np.where(np.isfinite(p), p, p0)
    f_h, _ = halves.residual(np.repeat(pq, 4, 0))
    u_h = np.einsum("ij,ij->i", np.repeat(pq, 4, 0) - a, ht) / hl
    phi = basis(u_h)
    sd_h = np.sqrt(np.einsum("gi,gij,gj->g", phi, cov_h, phi))
    off = (np.abs(f_h) > np.maximum(STEP_SIGMAS * sd_h, STEP_MIN_PX)) & good_h
    stepped = off.reshape(K, 4).any(1) & fine
    fine &= ~stepped
    folded = use_k.reshape(K, 2).any(1)
    for f, x in zip(flags, (fine_fit, stepped, fine, folded, near)):
        f[idx] = x
    out_p[idx] = p
    return _Refined(out_p, reliable, *flags, rms_median)
