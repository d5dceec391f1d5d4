"""recon.local_maps: the quadratic local map follows a curved sheet that a homography cannot, and
both kinds' Jacobians are the derivatives of their maps."""
from __future__ import annotations

import numpy as np

from recon.local_maps import LocalMaps


def _cylinder_image(x_mm, y_mm, radius_mm=36.0, f_px=7.7 * 300, dist_mm=300.0):
    """A sheet wrapped on a cylinder (x along the circumference), seen by a pinhole camera."""
    th = x_mm / radius_mm
    X, Z = radius_mm * np.sin(th), dist_mm - radius_mm * np.cos(th)
    return np.stack([f_px * X / Z, f_px * y_mm / Z], -1)


def _two_markers(cx, cy, s=9.3725, m=6.5):
    """The 8 corners of the two diagonal marker squares at a corner (cx, cy), in mm."""
    out = []
    for dx, dy in ((-0.5, -0.5), (0.5, 0.5)):
        mx, my = cx + dx * s, cy + dy * s
        out += [(mx - m / 2, my - m / 2), (mx + m / 2, my - m / 2), (mx + m / 2, my + m / 2),
                (mx - m / 2, my + m / 2)]
    return np.array(out)


def test_quadratic_predicts_the_corner_between_two_markers_on_a_cylinder():
    cx = np.array([-20.0, 0.0, 15.0, 30.0])            # from the front towards the silhouette
    src = np.stack([_two_markers(x, 5.0) for x in cx])
    dst = _cylinder_image(src[..., 0], src[..., 1])
    corner = np.column_stack([cx, np.full(len(cx), 5.0)])
    truth = _cylinder_image(corner[:, 0], corner[:, 1])
    H = LocalMaps.fit(src, dst)
    Q = LocalMaps.fit(src, dst, quad=np.ones(len(cx), bool))
    err_h = np.linalg.norm(H.apply(corner) - truth, axis=1)
    err_q = np.linalg.norm(Q.apply(corner) - truth, axis=1)
    assert err_h.max() > 1.0                              # the bow a homography misses (px)
    assert err_q.max() < 0.1 * err_h.max() and err_q.max() < 0.2
    # too few points for a quadratic with redundancy: stays a homography
    few = LocalMaps.fit(src[:, :4], dst[:, :4], quad=np.ones(len(cx), bool))
    assert not few.quad.any()


def test_jacobians_are_the_maps_derivatives():
    rng = np.random.default_rng(0)
    src = np.stack([_two_markers(x, y) for x, y in rng.uniform(-25, 25, (6, 2))])
    dst = _cylinder_image(src[..., 0], src[..., 1])
    maps = LocalMaps.fit(src, dst, quad=np.arange(6) % 2 == 0).shifted(rng.normal(0, 2, (6, 2)))
    x = src.mean(1) + rng.normal(0, 3, (6, 2))
    J = maps.jacobian(x)
    h = 1e-5
    for e in range(2):
        d = np.zeros(2)
        d[e] = h
        num = (maps.apply(x + d) - maps.apply(x - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, e], num, rtol=1e-6, atol=1e-6)


def test_rows_are_taken_put_and_shifted_as_a_batch():
    src = np.stack([_two_markers(x, 0.0) for x in (-10.0, 0.0, 10.0)])
    dst = _cylinder_image(src[..., 0], src[..., 1])
    maps = LocalMaps.fit(src, dst, quad=np.array([True, False, True]))
    pts = src[:, :3]                                       # (K, 3, 2)
    full = maps.apply(pts)
    np.testing.assert_allclose(maps.take([2, 0]).apply(pts[[2, 0]]), full[[2, 0]])
    np.testing.assert_allclose(maps.tile(2).apply(np.concatenate([pts, pts])),
                               np.concatenate([full, full]))
    ident = LocalMaps.identity(3).put([1], maps.take([1]))
    np.testing.assert_allclose(ident.apply(pts)[1], full[1])
    np.testing.assert_allclose(ident.apply(pts)[0], pts[0])
    np.testing.assert_allclose(maps.shifted(np.ones((3, 2))).apply(pts), full + 1.0)
