"""The compiled edge loops (recon.edge_kernels, through recon.edge_fit) against the numpy array
code they replaced (transcribed below as the reference, unchanged but for names), on synthetic
edges: same edge positions, flags, curves and covariances."""
from __future__ import annotations

import numpy as np
import pytest

from recon.edge_fit import (EDGE_FIT_MAX_RMS_PX, KINKED_LINE, KINKED_QUAD, LINE, QUAD, _COLUMNS,
                            _edge_windows, basis, bend_f, fit_curves, intersect,
                            sample_segments)


# ---- reference: the numpy implementation before recon.edge_kernels --------------------------

def ref_segment_linear_fit(seg, x, y, ok, n_seg):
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


def ref_edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw, drift):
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
        dark = ref_segment_linear_fit(seg, st, dark, inside, n_seg)
        light = ref_segment_linear_fit(seg, st, light, inside, n_seg)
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


def ref_fit_curves(p, grp, n_grp, origin, t_hat, n_hat, scale, kind, split=None, min_pts=4,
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
    return coef, rms, rss, cnt, good, cov



def ref_intersect(p0, c1: Curves, c2: Curves, n_iter=12):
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


def ref_poly_fits(V, n, grp, n_grp, w, degrees):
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


def ref_poly_residual(V, n, grp, coef):
    return n - np.einsum("ni,ni->n", V[:, :coef.shape[1]], coef[grp])


def ref_bend_f(p, grp, n_grp, origin, t_hat, n_hat, scale, min_pts=12, n_iter=3):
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
        r4 = ref_poly_residual(V, n, grp, ref_poly_fits(V, n, grp, n_grp, w, (4,))[0])
        cnt = np.bincount(grp, w, n_grp)
        sigma = 1.2533 * np.bincount(grp, w * np.abs(r4), n_grp) / np.maximum(cnt, 1.0)
        new_keep = np.abs(r4) <= np.maximum(3.5 * sigma, 0.05)[grp]
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    w = keep.astype(float)
    cnt = np.bincount(grp, w, n_grp)
    c4, c2 = ref_poly_fits(V, n, grp, n_grp, w, (4, 2))
    rss4 = np.bincount(grp, w * ref_poly_residual(V, n, grp, c4) ** 2, n_grp)
    rss2 = np.bincount(grp, w * ref_poly_residual(V, n, grp, c2) ** 2, n_grp)
    f = 0.5 * (rss2 - rss4) / np.maximum(rss4 / np.maximum(cnt - 5.0, 1.0), 1e-12)
    excess = np.sqrt(np.maximum(rss2 - rss4, 0.0) / np.maximum(cnt, 1.0))
    few = cnt < min_pts
    return np.where(few, 0.0, f), np.where(few, 0.0, excess)


def ref_sample_segments(a, b, hw, guards, skip_b=0.0, blur_px=1.0, max_samples=48):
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


# ---- synthetic data -------------------------------------------------------------------------

def _edge_image(rng, H=240, W=320, n_edges=12):
    """Blurred, noisy straight edges (dark below/right of each), with their sample windows."""
    img = np.full((H, W), 200.0)
    yy, xx = np.mgrid[0:H, 0:W]
    horiz, st, c0, dark_high, seg = [], [], [], [], []
    for s in range(n_edges):
        h = bool(s % 2)
        y0 = rng.uniform(15, (H if h else W) - 15)
        slope = rng.uniform(-0.15, 0.15)
        lo, hi = (s * 25) % 200 + 10, (s * 25) % 200 + 10 + int(rng.integers(5, 30))
        along = np.arange(lo, hi)
        if h:
            edge = y0 + slope * (xx - lo)
            band = (xx >= lo - 8) & (xx < hi + 8)
            d = yy - edge
        else:
            edge = y0 + slope * (yy - lo)
            band = (yy >= lo - 8) & (yy < hi + 8)
            d = xx - edge
        t = np.clip(d / 1.2 + 0.5, 0, 1)
        img = np.where(band & (np.abs(d) < 9), 200 - 150 * t, img)
        horiz += [h] * len(along)
        st += list(along)
        c0 += list(y0 + slope * (along - lo) + rng.normal(0, 0.8, len(along)))
        dark_high += [True] * len(along)
        seg += [s] * len(along)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    return (img, np.array(horiz), np.array(st, np.int64), np.array(c0), np.array(dark_high),
            np.array(seg, np.int64), n_edges)


@pytest.mark.parametrize("hw", [1, 2, 3, 4, 5])
def test_edge_windows_match_the_array_code(hw):
    rng = np.random.default_rng(hw)
    img, horiz, st, c0, dark_high, seg, n_seg = _edge_image(rng)
    # a few windows off the image and against its border: the clipping paths
    st[:3] = [-2, 0, 10 ** 4]
    c0[3:6] = [0.4, 1e4, -3.0]
    drift = max(2.0 * hw, 3.0)
    e_ref, ok_ref = ref_edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw, drift)
    e, ok = _edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw, drift)
    assert ok.sum() > 0.5 * len(ok)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(e, e_ref, rtol=0, atol=1e-9)


def _curve_groups(rng, n_grp=40):
    kinds = rng.choice([LINE, QUAD, KINKED_LINE, KINKED_QUAD], n_grp)
    grp, p = [], []
    for g in range(n_grp):
        m = int(rng.choice([3, 6, 10, 25, 60]))          # some too few for their kind: weak
        u = np.sort(rng.uniform(-1, 1, m))
        n = 0.3 + 0.2 * u + 0.1 * u * u + 0.05 * np.where(u > 0, u, 0) + rng.normal(0, 0.04, m)
        n[rng.random(m) < 0.1] += rng.choice([-1, 1]) * 1.5            # outliers to clip
        grp += [g] * m
        p += list(zip(u * 20.0, n))
    p = np.array(p)
    grp = np.array(grp, np.int64)
    origin = rng.normal(0, 1, (n_grp, 2))
    ang = rng.uniform(0, np.pi, n_grp)
    t_hat = np.column_stack([np.cos(ang), np.sin(ang)])
    n_hat = np.column_stack([-t_hat[:, 1], t_hat[:, 0]])
    pts = origin[grp] + p[:, :1] * t_hat[grp] + p[:, 1:] * n_hat[grp]
    return pts, grp, n_grp, origin, t_hat, n_hat, np.full(n_grp, 20.0), kinds


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_curves_match_the_array_code(seed):
    rng = np.random.default_rng(seed)
    pts, grp, n_grp, origin, t_hat, n_hat, scale, kinds = _curve_groups(rng)
    split = rng.uniform(-0.2, 0.2, n_grp)
    curves, rms, rss, cnt, good, cov = fit_curves(pts, grp, n_grp, origin, t_hat, n_hat, scale,
                                                  kinds, split, with_cov=True)
    ref = ref_fit_curves(pts, grp, n_grp, origin, t_hat, n_hat, scale, kinds, split)
    assert 0 < good.sum() < n_grp                          # both outcomes exercised
    for got, want in zip((curves.coef, rms, rss, cnt, good, cov), ref):
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
def test_intersections_match_the_array_code(seed):
    rng = np.random.default_rng(seed)
    pts, grp, n_grp, origin, t_hat, n_hat, scale, kinds = _curve_groups(rng)
    c, *_ = fit_curves(pts, grp, n_grp, origin, t_hat, n_hat, scale, kinds)
    other = rng.permutation(n_grp)
    other[:2] = [0, 1]                                    # a curve crossing itself: parallel
    p0 = origin + rng.normal(0, 2.0, (n_grp, 2))
    p = intersect(p0, c, c.take(other))
    want = ref_intersect(p0, c, c.take(other))
    assert np.isnan(p[:2]).all() and np.isfinite(p).all(1).sum() > n_grp // 2
    np.testing.assert_allclose(p, want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_bend_f_matches_the_array_code(seed):
    rng = np.random.default_rng(seed)
    pts, grp, n_grp, origin, t_hat, n_hat, scale, _ = _curve_groups(rng)
    bent = grp % 3 == 0                                   # an S on every third group
    u = np.einsum("ij,ij->i", pts - origin[grp], t_hat[grp]) / scale[grp]
    pts = pts + (0.3 * np.sin(3 * u) * bent)[:, None] * n_hat[grp]
    f, ex = bend_f(pts, grp, n_grp, origin, t_hat, n_hat, scale)
    f_ref, ex_ref = ref_bend_f(pts, grp, n_grp, origin, t_hat, n_hat, scale)
    assert (f > 20).any() and (f[f > 0] < 20).any()
    np.testing.assert_allclose(f, f_ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ex, ex_ref, rtol=1e-6, atol=1e-12)


def test_segment_samples_match_the_array_code():
    rng = np.random.default_rng(3)
    S = 200
    a = rng.uniform(0, 500, (S, 2))
    b = a + rng.normal(0, 60, (S, 2))
    b[:3] = a[:3]                                          # zero-length segments
    b[3, 1] = a[3, 1]                                      # exactly horizontal
    hw = rng.integers(1, 6, S)
    guards = [(a, rng.normal(0, 1, (S, 2))), (b, rng.normal(0, 1, (S, 2)))]
    skip = rng.uniform(0, 8, S)
    got = sample_segments(a, b, hw, guards, skip_b=skip, max_samples=24)
    want = ref_sample_segments(a, b, hw, guards, skip_b=skip, max_samples=24)
    unguarded = sample_segments(a, b, hw, [], skip_b=skip, max_samples=24)
    assert 1000 < len(got[0]) < len(unguarded[0])          # the guards cut some samples
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w) if g.dtype != float else np.testing.assert_allclose(
            g, w, rtol=0, atol=1e-9)
