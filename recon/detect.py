"""Target detection in one image: ArUco markers and ChArUco-style membrane corners, sub-pixel.

Markers are found by OpenCV's ArUco detector (on a 2×-reduced copy of images larger than
``DETECT_MAX_SIDE_PX``: detection only needs the id and a rough outline) and then refined on the
full image by fitting the four outer edges of the black border and intersecting them.
``CORNER_REFINE_SUBPIX`` is not used: on an L-shaped corner it is pulled ~0.2 px inward.

Edge positions come from pixel sums across the edge. With area sampling and a symmetric blur the
dark area in a window across an edge equals the distance from the window's dark end to the edge,
whatever the edge's sub-pixel phase, so the estimate carries no phase bias. Edges are fitted with
a quadratic along their chord (a marker on the curved, refracted membrane has bowed edges: a
straight-line fit would move its corners by a fraction of the sagitta).

ChArUco membrane corners: each inner chessboard corner touches two diagonal marker squares. The
corner is predicted from the homography of those two markers' eight refined corners, or of the
one marker's four when only one is seen (local only: the sheet is curved and refracted, so no
global planar fit), and refined as the crossing of the two chessboard edges through it, each
fitted over both sides of the corner: as one smooth quadratic, or as two quadratics meeting at the
corner when an F-test says the edge is folded there (a shear band). A corner is dropped, and
counted in ``warnings``, when its two markers disagree about it, its neighbourhood is too
foreshortened for the edge windows (near the silhouette), an edge fit fails (occlusion), or one
half-edge fitted on its own misses the corner (a step in the sheet right next to it).

Pixels follow OpenCV: the centre of the top-left pixel is (0, 0). A marker's measured point is
the intersection of its refined corners' diagonals (the chord-plane bias of a marker on a curved
surface is corrected in 3D, not here).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from recon.observations import ImageDetections
from recon.targets import TargetLayout

DETECT_MAX_SIDE_PX = 2600    # images with a longer side are detected at half size, refined at full
HW_MIN, HW_MAX = 1, 5        # half-width (px) of the windows across an edge
XC_NARROW_PX = 4.0           # X-corners with less white margin (px) get 1-px windows: only
                             # trusted where seen nearly square-on
EDGE_FIT_MAX_RMS_PX = 0.25   # an edge whose fit residual is worse is occluded or not an edge
ROUGH_EDGE_FACTOR, ROUGH_EDGE_MIN_PX = 3.0, 0.06   # marker edge rms limit: × the image's median
FOLD_F = 10.0                # F statistic above which an X-corner's edge is fitted as folded
STEP_SIGMAS, STEP_MIN_PX = 5.0, 0.05   # a half-edge missing its X-corner by more is a step
REACH = 0.65                 # X-corner edges are sampled out to this fraction of a square


# ----------------------------------------------------------------------------------------------
# Layout-derived constants (cached per layout)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Board:
    """The ChArUco sheet's geometry in board mm (x right, y down), OpenCV CharucoBoard order."""

    marker_ids: np.ndarray      # (Nm,) marker id of each board marker
    marker_mm: np.ndarray       # (Nm, 4, 2) marker corners
    corners_mm: np.ndarray      # (Nc, 2) inner chessboard corners; index = corner id
    diagonal: np.ndarray        # (Nc, 2) board-marker indices of the two marker squares at a corner
    dark_sign: np.ndarray       # (Nc, 2, 2) [edge x|y, half −|+]: side (±1 along the other axis)
    square_mm: float            #   of the black square next to that half-edge
    marker_size_mm: float


@dataclass(frozen=True)
class _Layout:
    detector: cv2.aruco.ArucoDetector
    valid_ids: frozenset
    bits: int                   # cells across a marker including its black border
    margin_bits: dict           # id → white margin round the marker in bits, where it is known
    board: _Board | None


def _board_geometry(layout: TargetLayout) -> _Board:
    cs = layout.membrane_charuco
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    ids = np.arange(cs.first_id, cs.first_id + cs.n_markers, dtype=np.int32)
    board = cv2.aruco.CharucoBoard((int(cs.squares_x), int(cs.squares_y)), float(cs.square_mm),
                                   float(cs.marker_mm), d, ids)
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
    return _Board(marker_ids, marker_mm, corners_mm, diagonal, dark, s, float(cs.marker_mm))


def detector_parameters() -> cv2.aruco.DetectorParameters:
    """ArUco detector settings: no OpenCV corner refinement (ours follows); thresholds tuned."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    p.adaptiveThreshWinSizeMin = 5
    p.adaptiveThreshWinSizeMax = 21
    p.adaptiveThreshWinSizeStep = 16
    p.minMarkerPerimeterRate = 0.02
    return p


@lru_cache(maxsize=8)
def _layout_info(layout: TargetLayout) -> _Layout:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    detector = cv2.aruco.ArucoDetector(d, detector_parameters())
    valid = frozenset(int(i) for ids in layout.ids_by_group().values() for i in ids)
    bits = int(d.markerSize) + 2
    margin: dict[int, float] = {}
    board = None
    if layout.membrane_style == "charuco":
        board = _board_geometry(layout)
        cs = layout.membrane_charuco
        m = 0.5 * (cs.square_mm - cs.marker_mm) / (cs.marker_mm / bits)
        margin = {int(i): m for i in cs.ids}
    return _Layout(detector, valid, bits, margin, board)


# ----------------------------------------------------------------------------------------------
# Sub-pixel edge location (vectorised over all windows of an image)
# ----------------------------------------------------------------------------------------------
def _segment_linear_fit(seg, x, y, ok, n_seg):
    """Per segment least-squares line y ≈ a + b·x over the ``ok`` samples, evaluated at x."""
    w = ok.astype(float)
    xm = np.bincount(seg, w * x, n_seg)
    cnt = np.bincount(seg, w, n_seg)
    cnt_s = np.maximum(cnt, 1.0)
    xm = xm / cnt_s
    ym = np.bincount(seg, w * y, n_seg) / cnt_s
    dx = x - xm[seg]
    sxx = np.bincount(seg, w * dx * dx, n_seg)
    sxy = np.bincount(seg, w * dx * (y - ym[seg]), n_seg)
    slope = np.where((cnt > 3) & (sxx > 0), sxy / np.where(sxx > 0, sxx, 1.0), 0.0)
    return ym[seg] + slope[seg] * dx


def _edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw, drift):
    """Edge positions across ``2·hw + 1``-pixel windows, one window per sample (same hw).

    horiz: the edge is nearer horizontal (windows are pixel columns at x = st, across = y);
    else windows are pixel rows at y = st, across = x. c0: predicted across coordinate.
    dark_high: the dark side is towards larger across coordinates. Dark and light levels are
    the windows' end pixels, smoothed by a linear trend along each segment ``seg``. Windows are
    re-centred on the measured edge until they stop moving.
    Returns (across position, ok)."""
    H, W = img.shape
    flat = img.reshape(-1)
    n_ac = np.where(horiz, H, W)
    n_ax = np.where(horiz, W, H)
    # oriented window: pixel j = 0 … 2hw at across = ci + sgn·(hw − j), the dark end first
    sgn = np.where(dark_high, 1, -1)
    step_ac = np.where(horiz, W, 1) * sgn                 # flat-index step along the window
    base_ax = np.where(horiz, st, st * W)                 # flat-index part of the step coordinate
    stride_ac = np.where(horiz, W, 1)
    j = np.arange(2 * hw + 1)
    k = int(np.clip(hw - 1, 1, 3))                        # plateau pixels for each level
    e = c0.astype(np.float64)
    ci = np.rint(c0).astype(np.int64)
    in_ax = (st >= 0) & (st < n_ax)
    todo = np.arange(len(st))
    prof = np.zeros((len(st), 2 * hw + 1), np.float32)
    inside = np.zeros(len(st), bool)
    for _ in range(4):
        c = ci[todo]
        inside[todo] = in_ax[todo] & (c - hw >= 0) & (c + hw < n_ac[todo])
        cc = np.where(inside[todo], c, np.clip(c, hw, n_ac[todo] - 1 - hw))
        first = base_ax[todo] + (cc + sgn[todo] * hw) * stride_ac[todo]
        idx = first[:, None] - step_ac[todo][:, None] * j
        prof[todo] = flat[np.clip(idx, 0, flat.size - 1)]
        dark = prof[:, :k].mean(1)
        light = prof[:, -k:].mean(1)
        dark = _segment_linear_fit(seg, st, dark, inside, n_seg)
        light = _segment_linear_fit(seg, st, light, inside, n_seg)
        contrast = light - dark
        f_dark = np.clip((light[:, None] - prof) / np.maximum(contrast, 1e-6)[:, None],
                         -0.5, 1.5).sum(1)
        e = ci + sgn * (hw + 0.5 - f_dark)
        seg_c = np.bincount(seg, np.where(inside, contrast, 0.0), n_seg) / np.maximum(
            np.bincount(seg, inside.astype(float), n_seg), 1.0)
        ok = inside & (contrast > 0.3 * seg_c[seg]) & (np.abs(e - c0) <= drift)
        new_ci = np.where(ok, np.rint(e), ci).astype(np.int64)
        todo = np.nonzero(new_ci != ci)[0]
        ci = new_ci
        if len(todo) == 0:
            break
    return e, ok


def _edge_points(img, horiz, st, c0, dark_high, seg, n_seg, hw):
    """``_edge_windows`` for samples of mixed half-widths; returns (N, 2) points and ok."""
    e = np.zeros(len(st))
    ok = np.zeros(len(st), bool)
    for h in np.unique(hw):
        m = hw == h
        e[m], ok[m] = _edge_windows(img, horiz[m], st[m], c0[m], dark_high[m], seg[m], n_seg,
                                    int(h), drift=max(2.0 * h, 3.0))
    pts = np.where(horiz[:, None], np.column_stack([st, e]), np.column_stack([e, st]))
    return pts, ok


def _sample_segments(a, b, hw, guards, skip_b=0.0, blur_px=1.0, max_samples=48):
    """Integer steps along each segment a → b (stepping x when it is nearer horizontal, else y).

    A window (the sample's pixel, ±hw pixels across, widened by ``blur_px``) must stay clear of
    every guard line (p, d) of its segment: the crossing edge at an X-corner, the adjacent edges
    at a marker corner. ``skip_b``: length (px) left out at the b end. Long segments are
    sampled every few pixels, at most ``max_samples`` times.
    Returns per-sample (segment index, horiz, st, predicted across coordinate)."""
    d = b - a
    horiz = np.abs(d[:, 0]) >= np.abs(d[:, 1])
    ax = np.where(horiz, 0, 1)
    r = np.arange(len(a))
    a_ax = a[r, ax]
    d_ax = d[r, ax]
    length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    stop = a_ax + d_ax * np.clip(1.0 - skip_b / length, 0.0, 1.0)
    lo = np.ceil(np.minimum(a_ax, stop)).astype(np.int64)
    hi = np.floor(np.maximum(a_ax, stop)).astype(np.int64)
    span = np.maximum(hi - lo + 1, 0)
    stride = np.maximum(np.ceil(span / max_samples), 1).astype(np.int64)
    n = (span + stride - 1) // stride
    seg = np.repeat(r, n)
    first = np.repeat(np.cumsum(n) - n, n)
    st = lo[seg] + (np.arange(n.sum()) - first) * stride[seg]
    ac = 1 - ax[seg]
    slope = d[seg, ac] / np.where(d_ax[seg] == 0, 1.0, d_ax[seg])
    c0 = a[seg, ac] + (st - a_ax[seg]) * slope
    q = np.where(horiz[seg, None], np.column_stack([st, c0]), np.column_stack([c0, st]))
    half_ax = 0.5 + blur_px
    half_ac = hw[seg] + 0.5 + blur_px
    keep = np.ones(len(st), bool)
    for p, dl in guards:
        nl = np.column_stack([-dl[:, 1], dl[:, 0]])
        nl = nl / np.maximum(np.linalg.norm(nl, axis=1), 1e-12)[:, None]
        nl = nl[seg]
        dist = np.abs(np.einsum("ij,ij->i", q - p[seg], nl))
        n_ax = np.abs(np.where(horiz[seg], nl[:, 0], nl[:, 1]))
        n_ac = np.abs(np.where(horiz[seg], nl[:, 1], nl[:, 0]))
        keep &= dist > half_ax * n_ax + half_ac * n_ac
    return seg[keep], horiz[seg][keep], st[keep], c0[keep]


# Edge models along a group's chord, u = t/scale − u_split: a line, a quadratic, or two pieces
# (line or quadratic each side) meeting at u = 0 (a fold of the sheet at an X-corner).
LINE, QUAD, KINKED_LINE, KINKED_QUAD = 0, 1, 2, 3
_COLUMNS = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 0, 0], [1, 1, 0, 1, 0], [1, 1, 1, 1, 1]], bool)


def _basis(u):
    up = np.where(u > 0, u, 0.0)
    return np.stack([np.ones_like(u), u, u * u, up, up * u], -1)


def _dbasis(u):
    pos = (u > 0).astype(float)
    return np.stack([np.zeros_like(u), np.ones_like(u), 2 * u, pos, 2 * u * pos], -1)


@dataclass(frozen=True)
class _Curves:
    """Fitted edge curves, one per group: n = Σ coef·basis(t/scale − split) in each group's
    frame (origin, t_hat along the chord, n_hat across it)."""

    origin: np.ndarray
    t_hat: np.ndarray
    n_hat: np.ndarray
    scale: np.ndarray
    split: np.ndarray
    coef: np.ndarray     # (G, 5)

    def take(self, idx) -> "_Curves":
        return _Curves(*(x[idx] for x in (self.origin, self.t_hat, self.n_hat, self.scale,
                                          self.split, self.coef)))

    def residual(self, p):
        """Offset of points p (G, 2) across each curve and its gradient d/dp."""
        q = p - self.origin
        u = np.einsum("ij,ij->i", q, self.t_hat) / self.scale - self.split
        f = np.einsum("ij,ij->i", q, self.n_hat) - np.einsum("ij,ij->i", _basis(u), self.coef)
        dn = np.einsum("ij,ij->i", _dbasis(u), self.coef) / self.scale
        return f, self.n_hat - dn[:, None] * self.t_hat


def _fit_curves(p, grp, n_grp, origin, t_hat, n_hat, scale, kind, split=None, min_pts=4,
                n_iter=3):
    """Robust per-group least-squares edge curves of the given ``kind`` (G,) (3.5-sigma MAD
    clipping). Quadratic kinds fall back to lines on groups (or sides) with few points.
    Returns (_Curves, rms (G,), rss (G,), kept count (G,), good (G,), coefficient covariance
    (G, 5, 5))."""
    split = np.zeros(n_grp) if split is None else split
    q = p - origin[grp]
    u = np.einsum("ij,ij->i", q, t_hat[grp]) / scale[grp] - split[grp]
    n = np.einsum("ij,ij->i", q, n_hat[grp])
    phi = _basis(u)
    total = np.bincount(grp, None, n_grp)
    n_pos = np.bincount(grp, (u > 0).astype(float), n_grp)
    kind = np.asarray(kind).copy()
    few = np.minimum(n_pos, total - n_pos) < 8
    kind = np.where((kind == KINKED_QUAD) & few, KINKED_LINE, kind)
    kind = np.where((kind == QUAD) & (total < 12), LINE, kind)
    cols = _COLUMNS[kind]
    keep = np.ones(len(u), bool)
    used = np.nonzero(cols.any(0))[0]
    pairs = [(i, j) for i in used for j in used if j >= i]
    for it in range(n_iter + 1):
        w = keep.astype(float)
        A = np.zeros((n_grp, 5, 5))
        for i, j in pairs:
            A[:, i, j] = A[:, j, i] = np.bincount(grp, w * phi[:, i] * phi[:, j], n_grp)
        b = np.zeros((n_grp, 5))
        for i in used:
            b[:, i] = np.bincount(grp, w * n * phi[:, i], n_grp)
        mask = cols[:, :, None] & cols[:, None, :]
        A = np.where(mask, A, 0.0) + np.eye(5) * (~cols)[:, None, :]
        b = np.where(cols, b, 0.0)
        cnt = np.bincount(grp, w, n_grp)
        weak = cnt < np.maximum(cols.sum(1) + 1, min_pts)
        A[weak] = np.eye(5)
        b[weak] = 0.0
        # a whisker of ridge keeps degenerate groups (points all on one side) solvable
        A = A + np.eye(5) * (1e-9 * (np.einsum("gii->g", A) + 1.0))[:, None, None]
        coef = np.linalg.solve(A, b[..., None])[..., 0]
        r = n - np.einsum("ij,ij->i", phi, coef[grp])
        if it == n_iter:
            break
        # sigma clipping, sigma from the kept points' mean absolute residual
        sigma = 1.2533 * np.bincount(grp, w * np.abs(r), n_grp) / np.maximum(cnt, 1.0)
        new_keep = np.abs(r) <= np.maximum(3.5 * sigma, 0.05)[grp]
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    w = keep.astype(float)
    cnt = np.bincount(grp, w, n_grp)
    rss = np.bincount(grp, w * r * r, n_grp)
    rms = np.sqrt(rss / np.maximum(cnt, 1.0))
    good = (cnt >= min_pts) & (cnt >= 0.6 * total) & (rms <= EDGE_FIT_MAX_RMS_PX) & ~weak
    dof = np.maximum(cnt - cols.sum(1), 1.0)
    cov = np.linalg.inv(A) * (rss / dof)[:, None, None] * cols[:, :, None] * cols[:, None, :]
    return _Curves(origin, t_hat, n_hat, scale, split, coef), rms, rss, cnt, good, cov


def _intersect(p0, c1: _Curves, c2: _Curves, n_iter=12):
    """Intersection of two fitted curves per row by Newton iteration from p0 (G, 2)."""
    p = p0.copy()
    for _ in range(n_iter):
        f0, g0 = c1.residual(p)
        f1, g1 = c2.residual(p)
        det = g0[:, 0] * g1[:, 1] - g0[:, 1] * g1[:, 0]
        ok = np.abs(det) > 1e-6
        det = np.where(ok, det, 1.0)
        step = -np.column_stack([g1[:, 1] * f0 - g0[:, 1] * f1,
                                 -g1[:, 0] * f0 + g0[:, 0] * f1]) / det[:, None]
        step[~ok] = np.nan
        p = p + step
        if np.all(~np.isfinite(step) | (np.abs(step) < 1e-7)):
            break
    return p


def _frame(a, b):
    t = b - a
    length = np.maximum(np.linalg.norm(t, axis=1), 1e-9)
    t = t / length[:, None]
    return t, np.column_stack([-t[:, 1], t[:, 0]]), length


# ----------------------------------------------------------------------------------------------
# Marker corners
# ----------------------------------------------------------------------------------------------
def refine_marker_corners(img: np.ndarray, corners: np.ndarray, bits: int,
                          margin_bits: np.ndarray | None = None) -> np.ndarray:
    """Sub-pixel marker corners from the four outer edges of each marker's black border.

    corners: (M, 4, 2) approximate corners (OpenCV order, within ~1 px); bits: cells across a
    marker including the border (markerSize + 2); margin_bits: (M,) white margin round each marker
    in bits (≥ 1 assumed where unknown). Each edge is located in windows across it that stay
    inside the border ring and its margin, fitted with a quadratic (a line when short), and
    adjacent edges are intersected. Returns (M, 4, 2); rows with NaN where an edge failed."""
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        return c.copy()
    margin = np.ones(M) if margin_bits is None else np.minimum(np.asarray(margin_bits, float), 1.0)
    a = c.reshape(-1, 2)                                   # edge k: corner k → corner k+1
    b = np.roll(c, -1, axis=1).reshape(-1, 2)
    t_hat, n_hat, length = _frame(a, b)
    side = length.reshape(M, 4)
    across_len = np.minimum(np.roll(side, 1, 1), np.roll(side, -1, 1))   # sides k−1, k+1
    ring = across_len / bits * margin[:, None]
    # windows stay inside the border ring and the white margin, clear of the blur at their ends
    hw = np.clip(np.floor(ring - 2.0), HW_MIN, HW_MAX).astype(np.int64).ravel()
    prev = ((np.arange(4)[None] - 1) % 4 + 4 * np.arange(M)[:, None]).ravel()
    nxt = ((np.arange(4)[None] + 1) % 4 + 4 * np.arange(M)[:, None]).ravel()
    d_edge = b - a
    seg, horiz, st, c0 = _sample_segments(a, b, hw, [(a, d_edge[prev]), (b, d_edge[nxt])])
    centre = c.mean(1)
    inward = centre.repeat(4, 0) - 0.5 * (a + b)              # towards the dark marker
    ac = np.where(horiz, 1, 0)
    dark_high = inward[seg, ac] > 0
    pts, ok = _edge_points(img, horiz, st, c0, dark_high, seg, 4 * M, hw[seg])
    origin = 0.5 * (a + b)
    scale = 0.5 * length
    g = seg[ok]
    curves, rms, _, _, good, _ = _fit_curves(pts[ok], g, 4 * M, origin, t_hat, n_hat, scale,
                                          np.full(4 * M, QUAD))
    # an edge that a quadratic follows much worse than this image's other edges is bent by
    # something (a shear band across the marker, an occluder): its corners would be off
    if good.any():
        good &= rms <= max(ROUGH_EDGE_FACTOR * float(np.median(rms[good])), ROUGH_EDGE_MIN_PX)
    p = _intersect(a, curves.take(prev), curves)
    p[~(good[prev] & good)] = np.nan
    moved = np.linalg.norm(p - a, axis=1) > np.maximum(3.0, 0.15 * across_len.ravel())
    p[moved] = np.nan
    return p.reshape(M, 4, 2)


def diagonal_centres(corners: np.ndarray) -> np.ndarray:
    """(M, 4, 2) quadrilaterals → (M, 2) intersections of the diagonals 0–2 and 1–3."""
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    d1 = c[:, 2] - c[:, 0]
    d2 = c[:, 3] - c[:, 1]
    r = c[:, 1] - c[:, 0]
    den = d1[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * d1[:, 1]
    s = (r[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * r[:, 1]) / np.where(den == 0, np.nan, den)
    return c[:, 0] + s[:, None] * d1


# ----------------------------------------------------------------------------------------------
# ChArUco corners
# ----------------------------------------------------------------------------------------------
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


def refine_charuco_corners(img: np.ndarray, board: _Board, markers: dict[int, np.ndarray]):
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
    seg, horiz, st, c0 = _sample_segments(a, b, hw4, [(a, crossing)], skip_b=hw4 + 1.0,
                                          max_samples=24)
    # the dark square's side of each half-edge, in pixels
    other = e_axes[::-1]                                  # edge x → other axis y, and vice versa
    dark_mm = board.dark_sign[cand][..., None] * other[None, :, None, :]   # (K, 2, 2, 2)
    dark_px = np.einsum("kij,kehj->kehi", J, dark_mm).reshape(-1, 2)
    ac = np.where(horiz, 1, 0)
    dark_high = dark_px[seg, ac] > 0
    pts, ok = _edge_points(img, horiz, st, c0, dark_high, seg, 4 * K, hw4[seg])
    # one curve per edge through both halves: smooth, or folded at the corner (a shear band
    # through the corner bends the edges there) when the data demand it
    t_full = np.stack([tx, ty], 1).reshape(-1, 2)
    t_hat, n_hat, length = _frame(np.zeros_like(t_full), t_full)
    origin = np.repeat(p0, 2, 0)
    scale = 0.5 * length
    pk, gk = pts[ok], seg[ok] // 2
    smooth, rms_s, rss_s, cnt, good_s, _ = _fit_curves(pk, gk, 2 * K, origin, t_hat, n_hat, scale,
                                                np.full(2 * K, QUAD))
    p = _intersect(p0, smooth.take(slice(0, None, 2)), smooth.take(slice(1, None, 2)))
    q = np.where(np.isfinite(p), p, p0)
    split = np.einsum("ij,ij->i", np.repeat(q, 2, 0) - origin, t_hat) / scale
    kinked, rms_k, rss_k, _, good_k, _ = _fit_curves(pk, gk, 2 * K, origin, t_hat, n_hat, scale,
                                              np.full(2 * K, KINKED_QUAD), split)
    # F-test for the two (or four) extra parameters of the fold
    f_stat = (rss_s - rss_k) / 2.0 / np.maximum(rss_k / np.maximum(cnt - 5, 1), 1e-12)
    use_k = good_k & (~good_s | (f_stat > FOLD_F))
    curves = _Curves(*(np.where(use_k[:, None] if xs.ndim == 2 else use_k, xk, xs)
                       for xk, xs in zip((kinked.origin, kinked.t_hat, kinked.n_hat,
                                          kinked.scale, kinked.split, kinked.coef),
                                         (smooth.origin, smooth.t_hat, smooth.n_hat,
                                          smooth.scale, smooth.split, smooth.coef))))
    good = good_s | good_k
    rms = np.where(use_k, rms_k, rms_s)
    if good.any():
        good &= rms <= max(ROUGH_EDGE_FACTOR * float(np.median(rms[good])), ROUGH_EDGE_MIN_PX)
    p = _intersect(q, curves.take(slice(0, None, 2)), curves.take(slice(1, None, 2)))
    half_cnt = np.bincount(seg[ok], None, 4 * K).reshape(K, 2, 2)
    fine = good[0::2] & good[1::2] & (half_cnt >= 3).all((1, 2)) & np.isfinite(p).all(1)
    fine &= np.linalg.norm(p - p0, axis=1) <= np.maximum(2.0, 0.1 * s * sv[:, 1])
    n_failed = int((~fine).sum())
    # each half-edge on its own must pass through the corner: a step in an edge right next to
    # the corner (a shear band) is invisible to the whole-edge fits above
    ht, hn, hl = _frame(a, b)
    halves, _, _, _, good_h, cov_h = _fit_curves(pts[ok], seg[ok], 4 * K, a, ht, hn, hl,
                                                 np.full(4 * K, QUAD))
    pq = np.where(np.isfinite(p), p, p0)
    f_h, _ = halves.residual(np.repeat(pq, 4, 0))
    u_h = np.einsum("ij,ij->i", np.repeat(pq, 4, 0) - a, ht) / hl
    phi = _basis(u_h)
    sd_h = np.sqrt(np.einsum("gi,gij,gj->g", phi, cov_h, phi))
    off = (np.abs(f_h) > np.maximum(STEP_SIGMAS * sd_h, STEP_MIN_PX)) & good_h
    stepped = off.reshape(K, 4).any(1) & fine
    fine &= ~stepped
    stats = CornerStats(len(reliable), n_unreliable, n_failed, int(stepped.sum()),
                        int((use_k.reshape(K, 2).any(1) & fine).sum()), int((fine & ~pair).sum()))
    return cand[fine].astype(int), p[fine], stats


# ----------------------------------------------------------------------------------------------
# The image
# ----------------------------------------------------------------------------------------------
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
    refined = refine_marker_corners(gray, coarse, info.bits, margin)
    fine = np.isfinite(refined).all((1, 2))
    if (~fine).any():
        warnings.append(f"{int((~fine).sum())} markers dropped: an edge fit failed or is not "
                        "smooth (occlusion, shear band, foreshortening) "
                        f"(ids {', '.join(str(int(i)) for i in ids[~fine])})")
    order = np.argsort(ids[fine], kind="stable")
    m_ids, m_corners = ids[fine][order], refined[fine][order]
    c_ids, c_pts = np.zeros(0, int), np.zeros((0, 2))
    if info.board is not None:
        c_ids, c_pts, st = refine_charuco_corners(gray, info.board, dict(zip(m_ids, m_corners)))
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
