"""Batched local maps from board mm to image pixels: homographies and quadratic polynomials.

A ChArUco membrane sheet is curved (a cylinder of ~36 mm radius) and seen through a refracting
cell, so no planar map holds over it; the X-corner refinement predicts each corner from the
targets round it. A homography through two diagonal markers (8 points spanning two squares)
still misses the corner between them by 2–5 px at full resolution (the cylinder's bow across
the two squares), and one through the 8 neighbouring X-corners by ~8 px; a quadratic polynomial
(6 coefficients per image coordinate) through the same points follows the bow and misses by
0.02–0.1 px (measured on the rendered full-resolution sheared-sand set against the refined
corners). The quadratic needs redundant points round the corner: one marker alone, or
extrapolation to one side, stays with the homography.

One ``LocalMaps`` holds a batch of either kind, row by row, with an optional pixel offset (a
prediction moved onto a crossing found). Board mm: x right, y down; pixels: OpenCV's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def homographies(src, dst, w=None):
    """Batched DLT homographies src → dst: (K, P, 2) each, P ≥ 4, Hartley-normalised; w (K, P)
    0/1 leaves points out (their coordinates must still be finite). Returns (K, 3, 3)."""
    w = np.ones(src.shape[:2]) if w is None else np.asarray(w, float)
    wn = w / np.maximum(w.sum(1, keepdims=True), 1e-12)

    def norm(x):
        m = (x * wn[..., None]).sum(1, keepdims=True)
        s = np.sqrt(2.0) / np.maximum((np.linalg.norm(x - m, axis=2) * wn).sum(1), 1e-12)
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
    A = np.concatenate([r1, r2], 1) * np.concatenate([w, w], 1)[..., None]
    h = np.linalg.svd(A)[2][:, -1].reshape(K, 3, 3)
    Hm = np.linalg.inv(Td) @ h @ Ts
    return Hm / Hm[:, 2:3, 2:3]


def apply_homographies(Hm, x):
    """Homographies (K, 3, 3) applied to points (K, ..., 2)."""
    shp = x.shape
    if x.size == 0:
        return np.array(x, float)
    xx = x.reshape(len(x), -1, 2)
    p = np.einsum("kij,knj->kni", Hm[:, :, :2], xx) + Hm[:, None, :, 2]
    return (p[..., :2] / p[..., 2:3]).reshape(shp)


def homography_jacobians(Hm, x):
    """d(px)/d(mm) of homographies (K, 3, 3) at points (K, 2): (K, 2, 2)."""
    p = np.einsum("kij,kj->ki", Hm[:, :, :2], x) + Hm[:, :, 2]
    uv = p[:, :2] / p[:, 2:3]
    return (Hm[:, :2, :2] - uv[:, :, None] * Hm[:, None, 2, :2]) / p[:, 2, None, None]


def _quad_features(u):
    """[1, u, v, u², uv, v²] of normalised points (..., 2) → (..., 6)."""
    x, y = u[..., 0], u[..., 1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def _quad_feature_jacobian(u):
    """d features / d u at points (K, 2): (K, 6, 2)."""
    x, y = u[:, 0], u[:, 1]
    z, o = np.zeros_like(x), np.ones_like(x)
    return np.stack([np.stack([z, z], -1), np.stack([o, z], -1), np.stack([z, o], -1),
                     np.stack([2 * x, z], -1), np.stack([y, x], -1), np.stack([z, 2 * y], -1)], 1)


@dataclass(frozen=True)
class LocalMaps:
    """K local maps board mm → px: row k is the homography ``H[k]`` or, where ``quad[k]``, the
    quadratic ``features((x − centre) / scale) · Q`` (Q (6, 2)); ``offset`` (px) is added."""

    H: np.ndarray          # (K, 3, 3)
    Q: np.ndarray          # (K, 6, 2)
    centre: np.ndarray     # (K, 2) mm
    scale: np.ndarray      # (K,) mm
    quad: np.ndarray       # (K,) bool
    offset: np.ndarray     # (K, 2) px

    def __len__(self) -> int:
        return len(self.H)

    @staticmethod
    def from_homographies(H) -> "LocalMaps":
        K = len(H)
        return LocalMaps(np.asarray(H, float), np.zeros((K, 6, 2)), np.zeros((K, 2)),
                         np.ones(K), np.zeros(K, bool), np.zeros((K, 2)))

    @staticmethod
    def fit(src, dst, w=None, quad=None) -> "LocalMaps":
        """Maps through points src (K, P, 2) mm → dst (K, P, 2) px (w (K, P) 0/1 leaves points
        out): where ``quad`` (K,) (default: none), the least-squares quadratic (≥ 7 points, so
        that some redundancy is left), elsewhere a homography."""
        src, dst = np.asarray(src, float), np.asarray(dst, float)
        K, P, _ = src.shape
        w = np.ones((K, P)) if w is None else np.asarray(w, float)
        quad = np.zeros(K, bool) if quad is None else np.asarray(quad, bool) & (w.sum(1) >= 7)
        H = np.tile(np.eye(3), (K, 1, 1))           # a quadratic row's homography is not used
        if not quad.all():
            H[~quad] = homographies(src[~quad], dst[~quad], w[~quad])
        Q = np.zeros((K, 6, 2))
        centre = (src * w[..., None]).sum(1) / np.maximum(w.sum(1), 1.0)[:, None]
        scale = np.ones(K)
        if quad.any():
            d = np.where(w[quad][..., None] > 0, np.abs(src[quad] - centre[quad, None]), 0.0)
            scale[quad] = np.maximum(d.max((1, 2)), 1e-9)
            F = _quad_features((src[quad] - centre[quad, None]) / scale[quad, None, None])
            Fw = F * w[quad][..., None]
            A = np.einsum("kpi,kpj->kij", Fw, F) + 1e-12 * np.eye(6)
            b = np.einsum("kpi,kpd->kid", Fw, dst[quad])
            Q[quad] = np.linalg.solve(A, b)
        return LocalMaps(H, Q, centre, scale, quad, np.zeros((K, 2)))

    def apply(self, x):
        """The maps applied to points x (K, ..., 2) mm → px."""
        x = np.asarray(x, float)
        out = apply_homographies(self.H, x)
        if self.quad.any():
            q = self.quad
            xq = x[q]
            u = (xq - self.centre[q].reshape((-1,) + (1,) * (xq.ndim - 2) + (2,))) \
                / self.scale[q].reshape((-1,) + (1,) * (xq.ndim - 1))
            F = _quad_features(u)
            shp = F.shape
            out[q] = np.einsum("kni,kid->knd", F.reshape(len(F), -1, 6),
                               self.Q[q]).reshape(shp[:-1] + (2,))
        return out + self.offset.reshape((-1,) + (1,) * (x.ndim - 2) + (2,))

    def jacobian(self, x):
        """d(px)/d(mm) at points x (K, 2): (K, 2, 2)."""
        x = np.asarray(x, float)
        J = homography_jacobians(self.H, x)
        if self.quad.any():
            q = self.quad
            u = (x[q] - self.centre[q]) / self.scale[q, None]
            dF = _quad_feature_jacobian(u)                             # (k, 6, 2)
            J[q] = np.einsum("kid,kie->kde", self.Q[q], dF) / self.scale[q, None, None]
        return J

    @staticmethod
    def identity(K: int) -> "LocalMaps":
        return LocalMaps.from_homographies(np.tile(np.eye(3), (K, 1, 1)))

    def put(self, idx, other: "LocalMaps") -> "LocalMaps":
        """A copy with rows ``idx`` replaced by the rows of ``other``."""
        out = tuple(x.copy() for x in (self.H, self.Q, self.centre, self.scale, self.quad,
                                       self.offset))
        for a, b in zip(out, (other.H, other.Q, other.centre, other.scale, other.quad,
                              other.offset)):
            a[idx] = b
        return LocalMaps(*out)

    def take(self, idx) -> "LocalMaps":
        return LocalMaps(*(x[idx] for x in (self.H, self.Q, self.centre, self.scale, self.quad,
                                            self.offset)))

    def tile(self, n: int) -> "LocalMaps":
        return self.take(np.tile(np.arange(len(self)), n))

    def shifted(self, d) -> "LocalMaps":
        """The maps moved by d (K, 2) px."""
        return LocalMaps(self.H, self.Q, self.centre, self.scale, self.quad, self.offset + d)

    def where(self, mask, other: "LocalMaps") -> "LocalMaps":
        """Row k from self where mask[k], else from other."""
        m = np.asarray(mask, bool)

        def pick(a, b):
            return np.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

        return LocalMaps(*(pick(a, b) for a, b in zip(
            (self.H, self.Q, self.centre, self.scale, self.quad, self.offset),
            (other.H, other.Q, other.centre, other.scale, other.quad, other.offset))))
