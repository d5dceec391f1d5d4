"""Compiled inner loops of ``recon.edge_fit``: edge windows across edges, robust edge curves.

The refinement of one full-resolution image touches ~40 000 edge samples in a few thousand
small groups; as numpy array expressions that is hundreds of calls per group pass, and the
per-call cost (not the arithmetic) set the detector's speed. These loops do the same
arithmetic once per sample, compiled by numba (``cache=True``: compiled once per machine, into
``__pycache__``). ``recon.edge_fit`` keeps the documented interfaces; this module holds only
the loops, with the same inputs and outputs as the array code they replace
(``tests/test_edge_kernels.py`` checks them against a numpy transcription).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _segment_linear_fit(seg, x, y, ok, dirty, n_seg, out):
    """Per segment least-squares line y ≈ a + b·x over the ``ok`` samples, evaluated at x; only
    the segments marked ``dirty`` (the others' ``out`` is left as it is)."""
    n = len(seg)
    sw = np.zeros(n_seg)
    sx = np.zeros(n_seg)
    sy = np.zeros(n_seg)
    for i in range(n):
        if ok[i] and dirty[seg[i]]:
            g = seg[i]
            sw[g] += 1.0
            sx[g] += x[i]
            sy[g] += y[i]
    for g in range(n_seg):
        c = max(sw[g], 1.0)
        sx[g] /= c
        sy[g] /= c
    sxx = np.zeros(n_seg)
    sxy = np.zeros(n_seg)
    for i in range(n):
        if ok[i] and dirty[seg[i]]:
            g = seg[i]
            dx = x[i] - sx[g]
            sxx[g] += dx * dx
            sxy[g] += dx * (y[i] - sy[g])
    for i in range(n):
        g = seg[i]
        if dirty[g]:
            slope = sxy[g] / sxx[g] if (sw[g] > 3.0 and sxx[g] > 0.0) else 0.0
            out[i] = sy[g] + slope * (x[i] - sx[g])


@njit(cache=True, nogil=True)
def edge_windows(flat, H, W, horiz, st, c0, dark_high, seg, n_seg, hw, drift):
    """``recon.edge_fit._edge_windows``: edge positions across ``2·hw + 1``-pixel windows
    (flat: the image's pixels, row-major; hw (N,) and drift (N,) per sample, the same along a
    segment). A pass recomputes only the segments in which a window moved in the pass before
    (the others' levels and edges would come out the same). Returns (e, ok)."""
    N = len(st)
    size = H * W
    prof = np.zeros((N, 2 * max(hw.max() if N else 0, 0) + 1), np.float32)
    inside = np.zeros(N, np.bool_)
    ci = np.empty(N, np.int64)
    e = c0.copy()
    ok = np.zeros(N, np.bool_)
    redo = np.ones(N, np.bool_)
    dirty = np.ones(n_seg, np.bool_)
    moved = np.zeros(n_seg, np.bool_)
    dark_m = np.empty(N)
    light_m = np.empty(N)
    dark = np.empty(N)
    light = np.empty(N)
    sc = np.zeros(n_seg)
    nc = np.zeros(n_seg)
    x = st.astype(np.float64)
    for i in range(N):
        ci[i] = np.int64(np.rint(c0[i]))
    for _ in range(4):
        for i in range(N):
            if not redo[i]:
                continue
            h = hw[i]
            L = 2 * h + 1
            k = min(max(h - 1, 1), 3)
            n_ac = H if horiz[i] else W
            n_ax = W if horiz[i] else H
            sgn = 1 if dark_high[i] else -1
            stride = W if horiz[i] else 1
            base = st[i] if horiz[i] else st[i] * W
            c = ci[i]
            ins = st[i] >= 0 and st[i] < n_ax and c - h >= 0 and c + h < n_ac
            inside[i] = ins
            if not ins:
                c = min(max(c, h), n_ac - 1 - h)
            first = base + (c + sgn * h) * stride
            step = stride * sgn
            for j in range(L):
                idx = min(max(first - step * j, 0), size - 1)
                prof[i, j] = flat[idx]
            sd = np.float32(0.0)
            sl = np.float32(0.0)
            for j in range(k):
                sd += prof[i, j]
                sl += prof[i, L - k + j]
            dark_m[i] = sd / np.float32(k)
            light_m[i] = sl / np.float32(k)
        _segment_linear_fit(seg, x, dark_m, inside, dirty, n_seg, dark)
        _segment_linear_fit(seg, x, light_m, inside, dirty, n_seg, light)
        for g in range(n_seg):
            if dirty[g]:
                sc[g] = 0.0
                nc[g] = 0.0
        for i in range(N):
            if dirty[seg[i]] and inside[i]:
                sc[seg[i]] += light[i] - dark[i]
                nc[seg[i]] += 1.0
        moved[:] = False
        for i in range(N):
            g = seg[i]
            redo[i] = False
            if not dirty[g]:
                continue
            contrast = light[i] - dark[i]
            inv = 1.0 / max(contrast, 1e-6)
            f_dark = 0.0
            for j in range(2 * hw[i] + 1):
                f_dark += min(max((light[i] - prof[i, j]) * inv, -0.5), 1.5)
            sgn = 1 if dark_high[i] else -1
            e[i] = ci[i] + sgn * (hw[i] + 0.5 - f_dark)
            ok[i] = (inside[i] and contrast > 0.3 * (sc[g] / max(nc[g], 1.0))
                     and abs(e[i] - c0[i]) <= drift[i])
            new_ci = np.int64(np.rint(e[i])) if ok[i] else ci[i]
            if new_ci != ci[i]:
                redo[i] = True
                moved[g] = True
            ci[i] = new_ci
        if not moved.any():
            break
        dirty[:] = moved
    return e, ok


@njit(cache=True, nogil=True)
def _solve(A, b, M, x):
    """x ← the solution of A x = b (small dense system; Gaussian elimination with partial
    pivoting in the work matrix M, which is overwritten)."""
    n = len(b)
    for i in range(n):
        x[i] = b[i]
        for j in range(n):
            M[i, j] = A[i, j]
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        d = M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] / d
            if f != 0.0:
                for j in range(c, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for j in range(c + 1, n):
            s -= M[c, j] * x[j]
        x[c] = s / M[c, c]


@njit(cache=True, nogil=True)
def _basis_row(u, out):
    up = u if u > 0.0 else 0.0
    out[0] = 1.0
    out[1] = u
    out[2] = u * u
    out[3] = up
    out[4] = up * u


# Edge models along a group's chord (``recon.edge_fit``): a line, a quadratic, or two pieces
# (line or quadratic each side) meeting at u = 0 (a fold of the sheet at an X-corner)
LINE, QUAD, KINKED_LINE, KINKED_QUAD = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def fit_groups(p, grp, n_grp, origin, t_hat, n_hat, scale, split, kind, columns, min_pts,
               n_iter, max_rms, with_cov):
    """The robust per-group least squares of ``recon.edge_fit.fit_curves``: each group's points
    p (N, 2) in its frame (u along t_hat / scale − split, n along n_hat), n ≈ coef·basis(u) over
    the columns ``columns[kind]`` (quadratic kinds fall back to lines where a group, or a side
    of its split, has few points), 3.5-sigma clipping (sigma from the mean absolute residual),
    ``n_iter`` clipping passes at most; a group whose kept points stop changing is done (the
    passes after would give it the same fit). Returns (coef (G, 5), rms, rss, cnt, good,
    cov (G, 5, 5), zero unless ``with_cov``)."""
    N = len(p)
    phi = np.empty((N, 5))
    n = np.empty(N)
    total = np.zeros(n_grp)
    n_pos = np.zeros(n_grp)
    for i in range(N):
        g = grp[i]
        qx, qy = p[i, 0] - origin[g, 0], p[i, 1] - origin[g, 1]
        u = (qx * t_hat[g, 0] + qy * t_hat[g, 1]) / scale[g] - split[g]
        n[i] = qx * n_hat[g, 0] + qy * n_hat[g, 1]
        _basis_row(u, phi[i])
        total[g] += 1.0
        if u > 0.0:
            n_pos[g] += 1.0
    cols = np.empty((n_grp, 5), np.bool_)
    ncol = np.zeros(n_grp)
    for g in range(n_grp):
        k = kind[g]
        if k == KINKED_QUAD and min(n_pos[g], total[g] - n_pos[g]) < 8:
            k = KINKED_LINE
        if k == QUAD and total[g] < 12:
            k = LINE
        for c in range(5):
            cols[g, c] = columns[k, c]
            if cols[g, c]:
                ncol[g] += 1.0
    keep = np.ones(N, np.bool_)
    A = np.zeros((n_grp, 5, 5))
    b = np.zeros((n_grp, 5))
    coef = np.zeros((n_grp, 5))
    cnt = np.zeros(n_grp)
    weak = np.zeros(n_grp, np.bool_)
    r = np.zeros(N)
    M = np.empty((5, 5))
    sabs = np.zeros(n_grp)
    active = np.ones(n_grp, np.bool_)
    for it in range(n_iter + 1):
        for g in range(n_grp):
            if active[g]:
                A[g] = 0.0
                b[g] = 0.0
                cnt[g] = 0.0
        for i in range(N):
            g = grp[i]
            if not (keep[i] and active[g]):
                continue
            cnt[g] += 1.0
            for a_ in range(5):
                pa = phi[i, a_]
                b[g, a_] += n[i] * pa
                for c in range(a_, 5):
                    A[g, a_, c] += pa * phi[i, c]
        for g in range(n_grp):
            if not active[g]:
                continue
            Ag = A[g]
            for a_ in range(5):
                for c in range(a_ + 1, 5):
                    Ag[c, a_] = Ag[a_, c]
            for a_ in range(5):
                for c in range(5):
                    if not (cols[g, a_] and cols[g, c]):
                        Ag[a_, c] = 0.0
                if not cols[g, a_]:
                    Ag[a_, a_] = 1.0
                    b[g, a_] = 0.0
            weak[g] = cnt[g] < max(ncol[g] + 1.0, float(min_pts))
            if weak[g]:
                Ag[:] = 0.0
                b[g] = 0.0
                for a_ in range(5):
                    Ag[a_, a_] = 1.0
            tr = 0.0
            for a_ in range(5):
                tr += Ag[a_, a_]
            ridge = 1e-9 * (tr + 1.0)
            for a_ in range(5):
                Ag[a_, a_] += ridge
            _solve(Ag, b[g], M, coef[g])
        for i in range(N):
            g = grp[i]
            if not active[g]:
                continue
            s = 0.0
            for a_ in range(5):
                s += phi[i, a_] * coef[g, a_]
            r[i] = n[i] - s
        if it == n_iter:
            break
        sabs[:] = 0.0
        for i in range(N):
            if keep[i] and active[grp[i]]:
                sabs[grp[i]] += abs(r[i])
        changed = np.zeros(n_grp, np.bool_)
        for i in range(N):
            g = grp[i]
            if not active[g]:
                continue
            sigma = 1.2533 * sabs[g] / max(cnt[g], 1.0)
            k_new = abs(r[i]) <= max(3.5 * sigma, 0.05)
            if k_new != keep[i]:
                changed[g] = True
            keep[i] = k_new
        active &= changed
        if not active.any():
            break
    cnt[:] = 0.0
    rss = np.zeros(n_grp)
    for i in range(N):
        if keep[i]:
            cnt[grp[i]] += 1.0
            rss[grp[i]] += r[i] * r[i]
    rms = np.empty(n_grp)
    good = np.empty(n_grp, np.bool_)
    cov = np.zeros((n_grp, 5, 5))
    unit = np.zeros(5)
    col = np.empty(5)
    for g in range(n_grp):
        rms[g] = np.sqrt(rss[g] / max(cnt[g], 1.0))
        good[g] = (cnt[g] >= min_pts and cnt[g] >= 0.6 * total[g] and rms[g] <= max_rms
                   and not weak[g])
        if not with_cov:
            continue
        f = rss[g] / max(cnt[g] - ncol[g], 1.0)
        for c in range(5):
            if not cols[g, c]:
                continue
            unit[:] = 0.0
            unit[c] = 1.0
            _solve(A[g], unit, M, col)      # A is symmetric: row c of the inverse
            for a_ in range(5):
                if cols[g, a_]:
                    cov[g, c, a_] = col[a_] * f
    return coef, rms, rss, cnt, good, cov


@njit(cache=True, nogil=True)
def _curve_residual(px, py, o, t, nh, scale, split, coef):
    """Offset of (px, py) across one curve and its gradient (``Curves.residual``, one row)."""
    qx, qy = px - o[0], py - o[1]
    u = (qx * t[0] + qy * t[1]) / scale - split
    up = u if u > 0.0 else 0.0
    pos = 1.0 if u > 0.0 else 0.0
    f = (qx * nh[0] + qy * nh[1]) - (coef[0] + coef[1] * u + coef[2] * u * u + coef[3] * up
                                      + coef[4] * up * u)
    dn = (coef[1] + 2.0 * u * coef[2] + pos * coef[3] + 2.0 * u * pos * coef[4]) / scale
    return f, nh[0] - dn * t[0], nh[1] - dn * t[1]


@njit(cache=True, nogil=True)
def intersect_curves(p0, o1, t1, n1, s1, sp1, c1, o2, t2, n2, s2, sp2, c2, n_iter):
    """``recon.edge_fit.intersect``: Newton iterations from p0 (G, 2) for the crossing of
    curve 1 and curve 2 of each row, all rows until every step is below 1e-7 px (or NaN:
    parallel curves)."""
    G = len(p0)
    p = p0.copy()
    for _ in range(n_iter):
        done = True
        for g in range(G):
            f0, g0x, g0y = _curve_residual(p[g, 0], p[g, 1], o1[g], t1[g], n1[g], s1[g], sp1[g],
                                           c1[g])
            f1, g1x, g1y = _curve_residual(p[g, 0], p[g, 1], o2[g], t2[g], n2[g], s2[g], sp2[g],
                                           c2[g])
            det = g0x * g1y - g0y * g1x
            if abs(det) > 1e-6:
                sx = -(g1y * f0 - g0y * f1) / det
                sy = -(-g1x * f0 + g0x * f1) / det
            else:
                sx = np.nan
                sy = np.nan
            p[g, 0] += sx
            p[g, 1] += sy
            if np.isfinite(sx) and abs(sx) >= 1e-7:
                done = False
            if np.isfinite(sy) and abs(sy) >= 1e-7:
                done = False
        if done:
            break
    return p


@njit(cache=True, nogil=True)
def _poly_fit(mom, rhs, deg):
    """Least-squares polynomial of degree ``deg`` from its moments Σw·u^k, Σw·n·u^k."""
    m = deg + 1
    A = np.empty((m, m))
    tr = 0.0
    for i in range(m):
        for j in range(m):
            A[i, j] = mom[i + j]
        tr += A[i, i]
    for i in range(m):
        A[i, i] += 1e-9 * (tr + 1.0)
    x = np.empty(m)
    _solve(A, rhs[:m], np.empty((m, m)), x)
    return x


@njit(cache=True, nogil=True)
def _poly_eval(c, u):
    s = 0.0
    for k in range(len(c) - 1, -1, -1):
        s = s * u + c[k]
    return s


@njit(cache=True, nogil=True)
def _poly_moments(u, n, grp, keep, mom, rhs, cnt):
    """Per group Σu^k (k ≤ 8), Σn·u^k (k ≤ 4) and the count, over the kept samples."""
    mom[:] = 0.0
    rhs[:] = 0.0
    cnt[:] = 0.0
    for i in range(len(u)):
        if keep[i]:
            g = grp[i]
            cnt[g] += 1.0
            v = 1.0
            for k in range(9):
                mom[g, k] += v
                if k < 5:
                    rhs[g, k] += n[i] * v
                v *= u[i]


@njit(cache=True, nogil=True)
def bend_fits(u, n, grp, n_grp, n_iter):
    """The fits of ``recon.edge_fit.bend_f``: per group, a quartic with 3.5-sigma clipping
    (``n_iter`` passes) and, on the kept samples, the quartic's and a quadratic's residual sums.
    Returns (kept count, RSS quartic, RSS quadratic), each (G,)."""
    N = len(u)
    keep = np.ones(N, np.bool_)
    mom = np.zeros((n_grp, 9))
    rhs = np.zeros((n_grp, 5))
    c4 = np.zeros((n_grp, 5))
    cnt = np.zeros(n_grp)
    r4 = np.zeros(N)

    for _ in range(n_iter):
        _poly_moments(u, n, grp, keep, mom, rhs, cnt)
        for g in range(n_grp):
            c4[g] = _poly_fit(mom[g], rhs[g], 4)
        sabs = np.zeros(n_grp)
        for i in range(N):
            r4[i] = n[i] - _poly_eval(c4[grp[i]], u[i])
            if keep[i]:
                sabs[grp[i]] += abs(r4[i])
        changed = False
        for i in range(N):
            g = grp[i]
            sigma = 1.2533 * sabs[g] / max(cnt[g], 1.0)
            k_new = abs(r4[i]) <= max(3.5 * sigma, 0.05)
            if k_new != keep[i]:
                changed = True
            keep[i] = k_new
        if not changed:
            break
    _poly_moments(u, n, grp, keep, mom, rhs, cnt)
    c2 = np.zeros((n_grp, 3))
    for g in range(n_grp):
        c4[g] = _poly_fit(mom[g], rhs[g], 4)
        c2[g] = _poly_fit(mom[g], rhs[g], 2)
    rss4 = np.zeros(n_grp)
    rss2 = np.zeros(n_grp)
    for i in range(N):
        if keep[i]:
            g = grp[i]
            a = n[i] - _poly_eval(c4[g], u[i])
            b = n[i] - _poly_eval(c2[g], u[i])
            rss4[g] += a * a
            rss2[g] += b * b
    return cnt, rss4, rss2


@njit(cache=True, nogil=True)
def sample_segments(a, b, hw, guard_p, guard_d, skip_b, blur_px, max_samples):
    """``recon.edge_fit.sample_segments``: integer steps along each segment a → b (S, 2),
    kept where the sample's window clears every guard line (guard_p, guard_d: (n_guards, S, 2)).
    Returns (segment index, horiz, st, predicted across coordinate) per kept sample."""
    S = len(a)
    horiz = np.empty(S, np.bool_)
    lo = np.empty(S, np.int64)
    stride = np.empty(S, np.int64)
    count = np.empty(S, np.int64)
    for r in range(S):
        dx, dy = b[r, 0] - a[r, 0], b[r, 1] - a[r, 1]
        horiz[r] = abs(dx) >= abs(dy)
        ax = 0 if horiz[r] else 1
        d_ax = dx if horiz[r] else dy
        length = max(np.sqrt(dx * dx + dy * dy), 1e-9)
        stop = a[r, ax] + d_ax * min(max(1.0 - skip_b[r] / length, 0.0), 1.0)
        lo[r] = np.int64(np.ceil(min(a[r, ax], stop)))
        hi = np.int64(np.floor(max(a[r, ax], stop)))
        span = max(hi - lo[r] + 1, 0)
        stride[r] = max(np.int64(np.ceil(span / max_samples)), 1)
        count[r] = (span + stride[r] - 1) // stride[r]
    total = count.sum()
    seg = np.empty(total, np.int64)
    hz = np.empty(total, np.bool_)
    st = np.empty(total, np.int64)
    c0 = np.empty(total)
    m = 0
    n_g = guard_p.shape[0]
    for r in range(S):
        h = horiz[r]
        ax = 0 if h else 1
        ac = 1 - ax
        d_ax = b[r, ax] - a[r, ax]
        slope = (b[r, ac] - a[r, ac]) / (d_ax if d_ax != 0.0 else 1.0)
        half_ax = 0.5 + blur_px
        half_ac = hw[r] + 0.5 + blur_px
        for k in range(count[r]):
            s_ = lo[r] + k * stride[r]
            c = a[r, ac] + (s_ - a[r, ax]) * slope
            qx = s_ if h else c
            qy = c if h else s_
            keep = True
            for gi in range(n_g):
                nx, ny = -guard_d[gi, r, 1], guard_d[gi, r, 0]
                nn = max(np.sqrt(nx * nx + ny * ny), 1e-12)
                nx, ny = nx / nn, ny / nn
                dist = abs((qx - guard_p[gi, r, 0]) * nx + (qy - guard_p[gi, r, 1]) * ny)
                n_ax = abs(nx if h else ny)
                n_ac = abs(ny if h else nx)
                if not dist > half_ax * n_ax + half_ac * n_ac:
                    keep = False
                    break
            if keep:
                seg[m] = r
                hz[m] = h
                st[m] = s_
                c0[m] = c
                m += 1
    return seg[:m], hz[:m], st[:m], c0[:m]
