"""Sub-pixel edge location and edge-curve fitting, vectorised over all edges of an image.

Edge positions come from pixel sums across the edge. With area sampling and a symmetric blur the
dark area in a window across an edge equals the distance from the window's dark end to the edge,
whatever the edge's sub-pixel phase, so the estimate carries no phase bias. Edges are fitted with
a quadratic along their chord (a marker on the curved, refracted membrane has bowed edges: a
straight-line fit would move its corners by a fraction of the sagitta), or as two pieces meeting
at a point (a fold of the sheet at an X-corner); fitted curves are intersected by Newton steps.

Shared by the marker-corner (``recon.markers``) and X-corner (``recon.charuco_corners``)
refinements. Pixels follow OpenCV: the centre of the top-left pixel is (0, 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HW_MIN, HW_MAX = 1, 5        # half-width (px) of the windows across an edge
EDGE_FIT_MAX_RMS_PX = 0.25   # an edge whose fit residual is worse is occluded or not an edge
ROUGH_EDGE_FACTOR, ROUGH_EDGE_MIN_PX = 3.0, 0.06   # marker edge rms limit: × the image's median
BENT_EDGE_F, BENT_EDGE_MIN_PX = 20.0, 0.015   # a marker edge a quartic follows better than
#   this F, by more than this rms (px, in quadrature), is bent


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


def edge_points(img, horiz, st, c0, dark_high, seg, n_seg, hw):
    """``_edge_windows`` for samples of mixed half-widths; returns (N, 2) points and ok."""
    e = np.zeros(len(st))
    ok = np.zeros(len(st), bool)
    for h in np.unique(hw):
        m = hw == h
        e[m], ok[m] = _edge_windows(img, horiz[m], st[m], c0[m], dark_high[m], seg[m], n_seg,
                                    int(h), drift=max(2.0 * h, 3.0))
    pts = np.where(horiz[:, None], np.column_stack([st, e]), np.column_stack([e, st]))
    return pts, ok


def sample_segments(a, b, hw, guards, skip_b=0.0, blur_px=1.0, max_samples=48):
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


def basis(u):
    up = np.where(u > 0, u, 0.0)
    return np.stack([np.ones_like(u), u, u * u, up, up * u], -1)


def _dbasis(u):
    pos = (u > 0).astype(float)
    return np.stack([np.zeros_like(u), np.ones_like(u), 2 * u, pos, 2 * u * pos], -1)


@dataclass(frozen=True)
class Curves:
    """Fitted edge curves, one per group: n = Σ coef·basis(t/scale − split) in each group's
    frame (origin, t_hat along the chord, n_hat across it)."""

    origin: np.ndarray
    t_hat: np.ndarray
    n_hat: np.ndarray
    scale: np.ndarray
    split: np.ndarray
    coef: np.ndarray     # (G, 5)

    def take(self, idx) -> "Curves":
        return Curves(*(x[idx] for x in (self.origin, self.t_hat, self.n_hat, self.scale,
                                         self.split, self.coef)))

    def residual(self, p):
        """Offset of points p (G, 2) across each curve and its gradient d/dp."""
        q = p - self.origin
        u = np.einsum("ij,ij->i", q, self.t_hat) / self.scale - self.split
        f = np.einsum("ij,ij->i", q, self.n_hat) - np.einsum("ij,ij->i", basis(u), self.coef)
        dn = np.einsum("ij,ij->i", _dbasis(u), self.coef) / self.scale
        return f, self.n_hat - dn[:, None] * self.t_hat


def fit_curves(p, grp, n_grp, origin, t_hat, n_hat, scale, kind, split=None, min_pts=4,
                n_iter=3):
    """Robust per-group least-squares edge curves of the given ``kind`` (G,) (3.5-sigma MAD
    clipping). Quadratic kinds fall back to lines on groups (or sides) with few points.
    Returns (Curves, rms (G,), rss (G,), kept count (G,), good (G,), coefficient covariance
    (G, 5, 5))."""
    split = np.zeros(n_grp) if split is None else split
    q = p - origin[grp]
    u = np.einsum("ij,ij->i", q, t_hat[grp]) / scale[grp] - split[grp]
    n = np.einsum("ij,ij->i", q, n_hat[grp])
    phi = basis(u)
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
    return Curves(origin, t_hat, n_hat, scale, split, coef), rms, rss, cnt, good, cov


def intersect(p0, c1: Curves, c2: Curves, n_iter=12):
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


def frame(a, b):
    """Unit tangents, unit normals (tangent turned +90°) and lengths of the segments a → b."""
    t = b - a
    length = np.maximum(np.linalg.norm(t, axis=1), 1e-9)
    t = t / length[:, None]
    return t, np.column_stack([-t[:, 1], t[:, 0]]), length


def reject_rough(good, rms, median_px=None):
    """``good`` without the edges that a quadratic follows much worse than this image's other
    edges (bent by something: a shear band across the marker, an occluder). ``median_px``: the
    image's median edge rms when ``rms`` are not a fair sample of its edges (default: theirs)."""
    if median_px is None and good.any():
        median_px = float(np.median(rms[good]))
    if median_px is not None and np.isfinite(median_px):
        good &= rms <= max(ROUGH_EDGE_FACTOR * median_px, ROUGH_EDGE_MIN_PX)
    return good




def _poly_fits(V, n, grp, n_grp, w, degrees):
    """Per-group weighted least-squares polynomials n ≈ Σ c_d·u^d of each degree, from the
    powers V = u^k (N, 2·max(degrees) + 1) (the degrees share the moments Σw·u^k); returns
    their coefficients (G, deg + 1) in the order of ``degrees``."""
    top = max(degrees)
    K = V.shape[1]
    # grp is sorted: sums over each present group's run of rows
    present, start = np.unique(grp, return_index=True)
    mom = np.zeros((n_grp, K))
    rhs = np.zeros((n_grp, K))
    if len(grp):
        mom[present] = np.add.reduceat(w[:, None] * V, start, axis=0)
        rhs[present] = np.add.reduceat((w * n)[:, None] * V, start, axis=0)
    out = []
    for deg in degrees:
        k = np.arange(deg + 1)
        A = mom[:, k[:, None] + k[None]]
        A = A + np.eye(deg + 1) * (1e-9 * (np.einsum("gii->g", A) + 1.0))[:, None, None]
        out.append(np.linalg.solve(A, rhs[:, :deg + 1, None])[..., 0])
    return out


def _poly_residual(V, n, grp, coef):
    return n - np.einsum("ni,ni->n", V[:, :coef.shape[1]], coef[grp])


def bend_f(p, grp, n_grp, origin, t_hat, n_hat, scale, min_pts=12, n_iter=3):
    """F statistic of a quartic against a quadratic edge, per group: how much the two extra
    terms explain over the noise, (ΔRSS / 2) / (RSS₄ / (n − 5)). The bowing of a marker edge on
    the curved, refracted membrane is a quadratic; an edge that a shear band bends (an S across
    the band) is not, and its quadratic's ends, the corners, are off by a fraction of the slip
    although every view agrees on them. Samples are clipped as in ``fit_curves`` (3.5 sigma, on
    the quartic's residuals). Groups with fewer than ``min_pts`` samples get 0.
    Returns (F (G,), the rms the quartic removes, √(ΔRSS / n) (G,) px): on a sharp, low-noise
    image a straight edge's pixel-level wiggles can be significant yet far too small to matter."""
    order = np.argsort(grp, kind="stable")
    p, grp = p[order], grp[order]
    q = p - origin[grp]
    u = np.einsum("ij,ij->i", q, t_hat[grp]) / scale[grp]
    n = np.einsum("ij,ij->i", q, n_hat[grp])
    V = np.cumprod(np.column_stack([np.ones_like(u)] + [u] * 8), axis=1)     # u^0 … u^8
    keep = np.ones(len(u), bool)
    for _ in range(n_iter):
        w = keep.astype(float)
        r4 = _poly_residual(V, n, grp, _poly_fits(V, n, grp, n_grp, w, (4,))[0])
        cnt = np.bincount(grp, w, n_grp)
        sigma = 1.2533 * np.bincount(grp, w * np.abs(r4), n_grp) / np.maximum(cnt, 1.0)
        new_keep = np.abs(r4) <= np.maximum(3.5 * sigma, 0.05)[grp]
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    w = keep.astype(float)
    cnt = np.bincount(grp, w, n_grp)
    c4, c2 = _poly_fits(V, n, grp, n_grp, w, (4, 2))
    rss4 = np.bincount(grp, w * _poly_residual(V, n, grp, c4) ** 2, n_grp)
    rss2 = np.bincount(grp, w * _poly_residual(V, n, grp, c2) ** 2, n_grp)
    f = 0.5 * (rss2 - rss4) / np.maximum(rss4 / np.maximum(cnt - 5.0, 1.0), 1e-12)
    excess = np.sqrt(np.maximum(rss2 - rss4, 0.0) / np.maximum(cnt, 1.0))
    few = cnt < min_pts
    return np.where(few, 0.0, f), np.where(few, 0.0, excess)
