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

from recon.edge_kernels import (KINKED_LINE, KINKED_QUAD, LINE, QUAD, bend_fits,  # noqa: F401
                                 edge_windows, fit_groups, intersect_curves)
from recon.edge_kernels import sample_segments as _sample_segments

HW_MIN, HW_MAX = 1, 5        # half-width (px) of the windows across an edge
EDGE_FIT_MAX_RMS_PX = 0.25   # an edge whose fit residual is worse is occluded or not an edge
ROUGH_EDGE_FACTOR, ROUGH_EDGE_MIN_PX = 3.0, 0.06   # marker edge rms limit: × the image's median
BENT_EDGE_F, BENT_EDGE_MIN_PX = 20.0, 0.015   # a marker edge a quartic follows better than
#   this F, by more than this rms (px, in quadrature), is bent


def _edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw, drift):
    """Edge positions across ``2·hw + 1``-pixel windows, one window per sample.

    horiz: the edge is nearer horizontal (windows are pixel columns at x = st, across = y);
    else windows are pixel rows at y = st, across = x. c0: predicted across coordinate.
    dark_high: the dark side is towards larger across coordinates. hw, drift: per sample or
    one for all (the same along a segment). Dark and light levels are the mean of the
    ``min(max(hw − 1, 1), 3)`` pixels at each end of a window, smoothed by a linear trend along
    each segment ``seg``; the edge is where the window's dark area (each pixel's darkness
    between those levels, clipped to −0.5 … 1.5) ends. Windows are re-centred on the measured
    edge until they stop moving (4 passes at most); a sample is ok when its window is inside
    the image, its contrast above 0.3 of its segment's mean and the edge within ``drift`` of
    c0. Returns (across position, ok). (Loops: ``recon.edge_kernels``.)"""
    H, W = img.shape
    n = len(st)
    return edge_windows(np.ascontiguousarray(img).reshape(-1), H, W,
                        np.ascontiguousarray(horiz, np.bool_), np.ascontiguousarray(st, np.int64),
                        np.ascontiguousarray(c0, np.float64),
                        np.ascontiguousarray(dark_high, np.bool_),
                        np.ascontiguousarray(seg, np.int64), int(n_seg),
                        np.ascontiguousarray(np.broadcast_to(hw, (n,)), np.int64),
                        np.ascontiguousarray(np.broadcast_to(drift, (n,)), np.float64))


def edge_points(img, horiz, st, c0, dark_high, seg, n_seg, hw):
    """``_edge_windows`` for samples of half-widths hw (N,) (one per segment), each allowed to
    drift max(2·hw, 3) px; returns (N, 2) points and ok."""
    hw = np.asarray(hw, np.int64)
    e, ok = _edge_windows(img, horiz, st, c0, dark_high, seg, n_seg, hw,
                          np.maximum(2.0 * hw, 3.0))
    pts = np.where(horiz[:, None], np.column_stack([st, e]), np.column_stack([e, st]))
    return pts, ok


def sample_segments(a, b, hw, guards, skip_b=0.0, blur_px=1.0, max_samples=48):
    """Integer steps along each segment a → b (stepping x when it is nearer horizontal, else y).

    A window (the sample's pixel, ±hw pixels across, widened by ``blur_px``) must stay clear of
    every guard line (p, d) of its segment: the crossing edge at an X-corner, the adjacent edges
    at a marker corner. ``skip_b``: length (px) left out at the b end. Long segments are
    sampled every few pixels, at most ``max_samples`` times.
    Returns per-sample (segment index, horiz, st, predicted across coordinate)."""
    S = len(a)

    def per_segment(x, shape):
        return np.ascontiguousarray(np.broadcast_to(x, shape), np.float64)

    gp = np.array([per_segment(p, (S, 2)) for p, _ in guards]).reshape(-1, S, 2)
    gd = np.array([per_segment(d, (S, 2)) for _, d in guards]).reshape(-1, S, 2)
    return _sample_segments(per_segment(a, (S, 2)), per_segment(b, (S, 2)), per_segment(hw, (S,)),
                            gp, gd, per_segment(skip_b, (S,)), float(blur_px), int(max_samples))


# Edge models along a group's chord, u = t/scale − u_split: LINE, QUAD, KINKED_LINE,
# KINKED_QUAD (defined with the compiled fit, ``recon.edge_kernels``); _COLUMNS: each model's
# terms of ``basis``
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
               n_iter=3, with_cov=False):
    """Robust per-group least-squares edge curves of the given ``kind`` (G,) (3.5-sigma MAD
    clipping). Quadratic kinds fall back to lines on groups (or sides) with few points.
    Returns (Curves, rms (G,), rss (G,), kept count (G,), good (G,), coefficient covariance
    (G, 5, 5) if ``with_cov``, else None)."""
    split = np.zeros(n_grp) if split is None else np.asarray(split, np.float64)
    f64 = lambda x: np.ascontiguousarray(x, np.float64)
    coef, rms, rss, cnt, good, cov = fit_groups(
        f64(p).reshape(-1, 2), np.ascontiguousarray(grp, np.int64), int(n_grp), f64(origin),
        f64(t_hat), f64(n_hat), f64(scale), f64(split),
        np.ascontiguousarray(np.broadcast_to(kind, (n_grp,)), np.int64), _COLUMNS, int(min_pts),
        int(n_iter), EDGE_FIT_MAX_RMS_PX, bool(with_cov))
    cov = cov if with_cov else None
    return Curves(origin, t_hat, n_hat, scale, split, coef), rms, rss, cnt, good, cov


def intersect(p0, c1: Curves, c2: Curves, n_iter=12):
    """Intersection of two fitted curves per row by Newton iteration from p0 (G, 2); rows
    whose curves are parallel there come out NaN. (Loop: ``recon.edge_kernels``.)"""
    def parts(c):
        return tuple(np.ascontiguousarray(x, np.float64) for x in
                     (c.origin, c.t_hat, c.n_hat, c.scale, c.split, c.coef))
    return intersect_curves(np.array(p0, np.float64), *parts(c1), *parts(c2), int(n_iter))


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




def bend_f(p, grp, n_grp, origin, t_hat, n_hat, scale, min_pts=12, n_iter=3):
    """F statistic of a quartic against a quadratic edge, per group: how much the two extra
    terms explain over the noise, (ΔRSS / 2) / (RSS₄ / (n − 5)). The bowing of a marker edge on
    the curved, refracted membrane is a quadratic; an edge that a shear band bends (an S across
    the band) is not, and its quadratic's ends, the corners, are off by a fraction of the slip
    although every view agrees on them. Samples are clipped as in ``fit_curves`` (3.5 sigma, on
    the quartic's residuals). Groups with fewer than ``min_pts`` samples get 0.
    Returns (F (G,), the rms the quartic removes, √(ΔRSS / n) (G,) px): on a sharp, low-noise
    image a straight edge's pixel-level wiggles can be significant yet far too small to matter.
    (Loops: ``recon.edge_kernels``.)"""
    q = p - origin[grp]
    u = np.einsum("ij,ij->i", q, t_hat[grp]) / scale[grp]
    n = np.einsum("ij,ij->i", q, n_hat[grp])
    cnt, rss4, rss2 = bend_fits(u, n, np.ascontiguousarray(grp, np.int64), int(n_grp),
                                int(n_iter))
    f = 0.5 * (rss2 - rss4) / np.maximum(rss4 / np.maximum(cnt - 5.0, 1.0), 1e-12)
    excess = np.sqrt(np.maximum(rss2 - rss4, 0.0) / np.maximum(cnt, 1.0))
    few = cnt < min_pts
    return np.where(few, 0.0, f), np.where(few, 0.0, excess)
