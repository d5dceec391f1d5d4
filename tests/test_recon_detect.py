"""Target detection: sub-pixel marker corners and ChArUco X-corners without bias.

1. Synthetic flat boards drawn through a known homography (area-sampled, blurred, noisy):
   refined marker and X-corners against the homography's exact image of the board.
2. Rendered photo sets in /tmp/ds (skipped when absent): ids against the truth's groups, board
   corners unique and consistent with the neighbouring markers' local predictions, and pixels
   against an independent Fermat-principle projection of the true 3D points (tests/fermat.py).
3. Always (CI): a small render from tests.fakes, with a marker pasted twice and a marker from
   outside the layout pasted in.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.detect import detect_image
from recon.observations import ImageDetections
from recon.targets import CharucoSheet, TargetLayout

DS = Path("/tmp/ds")


# ----------------------------------------------------------------------------------------------
# 1. Synthetic boards with a known homography
# ----------------------------------------------------------------------------------------------
def _board(layout: TargetLayout):
    cs = layout.membrane_charuco
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    ids = np.arange(cs.first_id, cs.first_id + cs.n_markers, dtype=np.int32)
    board = cv2.aruco.CharucoBoard((cs.squares_x, cs.squares_y), cs.square_mm, cs.marker_mm, d,
                                   ids)
    obj = np.asarray(board.getObjPoints(), float)[:, :, :2]
    corners = np.asarray(board.getChessboardCorners(), float)[:, :2]
    bits = {int(i): cv2.aruco.generateImageMarker(d, int(i), d.markerSize + 2) > 127
            for i in np.asarray(board.getIds()).ravel()}
    return np.asarray(board.getIds()).ravel(), obj, corners, bits


def _draw_board(layout: TargetLayout, H: np.ndarray, size: tuple[int, int], ss: int = 6,
                blur_px: float = 0.5, noise_dn: float = 1.5, seed: int = 0) -> np.ndarray:
    """The board (mm, y down) imaged by homography H (mm → px): exact point samples on an
    ss × ss sub-grid per pixel averaged (area sampling), then blur and noise."""
    cs = layout.membrane_charuco
    ids, obj, _, bits = _board(layout)
    w, h = size
    s = cs.square_mm
    centres = obj.mean(1)
    white_sq = {tuple(np.floor(c / s).astype(int)) for c in centres}
    parity = sum(next(iter(white_sq))) % 2
    n = next(iter(bits.values())).shape[0]
    bit_mm = cs.marker_mm / n
    Hi = np.linalg.inv(H)
    u = (np.arange(w * ss) + 0.5) / ss - 0.5
    refl = np.zeros((h, w))
    for row in range(h):                      # one image row of sub-samples at a time
        v = row + (np.arange(ss) + 0.5) / ss - 0.5
        uu, vv = np.meshgrid(u, v)
        p = np.stack([uu, vv, np.ones_like(uu)], -1) @ Hi.T
        x, y = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
        i, j = np.floor(x / s).astype(int), np.floor(y / s).astype(int)
        on = (i >= 0) & (i < cs.squares_x) & (j >= 0) & (j < cs.squares_y)
        val = np.where(on, np.where((i + j) % 2 == parity, 1.0, 0.0), 1.0)
        for k, mid in enumerate(ids):
            tl = obj[k, 0]
            bi = np.floor((x - tl[0]) / bit_mm).astype(int)
            bj = np.floor((y - tl[1]) / bit_mm).astype(int)
            inside = (bi >= 0) & (bi < n) & (bj >= 0) & (bj < n)
            if inside.any():
                val[inside] = bits[int(mid)][bj[inside], bi[inside]]
        refl[row] = val.reshape(ss, w, ss).mean((0, 2))
    dn = 20.0 + 200.0 * refl
    dn = cv2.GaussianBlur(dn, (0, 0), blur_px)
    dn += np.random.default_rng(seed).normal(0.0, noise_dn, dn.shape)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def _homography(px_per_mm: float, origin, tilt: float, rot_deg: float) -> np.ndarray:
    a = np.deg2rad(rot_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    P = np.array([[1, 0, 0], [0, 1, 0], [tilt, 0.5 * tilt, 1]])     # mild perspective
    S = np.array([[px_per_mm, 0, origin[0]], [0, px_per_mm, origin[1]], [0, 0, 1]])
    return S @ R @ P


def _apply(H, pts):
    p = np.column_stack([pts, np.ones(len(pts))]) @ H.T
    return p[:, :2] / p[:, 2:]


SYNTHETIC = [
    # dictionary, squares, square mm, marker mm, px/mm, perspective, rotation °: markers of
    # 45–60 px (border ring ≥ 6 px), as membrane markers at full resolution
    ("DICT_5X5_1000", (5, 4), 10.0, 7.0, 7.0, 0.0015, 8.0),
    ("DICT_6X6_1000", (5, 4), 9.0, 6.8, 8.0, -0.001, -21.0),
    ("DICT_4X4_1000", (4, 4), 12.0, 8.0, 7.0, 0.001, 33.0),
]


def _synthetic_board(dictionary, squares, square_mm, marker_mm, px_per_mm, tilt, rot, noise_dn):
    """(layout, board mm → px homography, image) of a flat ChArUco board, its middle at the
    image's middle."""
    sheet = CharucoSheet(squares_x=squares[0], squares_y=squares[1], square_mm=square_mm,
                         marker_mm=marker_mm)
    layout = TargetLayout(dictionary=dictionary, membrane_charuco=sheet)
    w = int(squares[0] * square_mm * px_per_mm * 1.25) + 30
    h = int(squares[1] * square_mm * px_per_mm * 1.25) + 30
    H = _homography(px_per_mm, (0.0, 0.0), tilt / px_per_mm * 5, rot)
    mid = np.array([squares[0] * square_mm / 2, squares[1] * square_mm / 2])
    shift = np.array([w / 2, h / 2]) - _apply(H, mid[None])[0]
    H = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]]) @ H
    return layout, H, _draw_board(layout, H, (w, h), noise_dn=noise_dn)


@pytest.mark.parametrize("noise_dn", [0.0, 1.0])
@pytest.mark.parametrize("dictionary,squares,square_mm,marker_mm,px_per_mm,tilt,rot", SYNTHETIC)
def test_flat_board_corners_are_unbiased(dictionary, squares, square_mm, marker_mm, px_per_mm,
                                         tilt, rot, noise_dn):
    """Noise-free: what is left is the estimator's bias. With sensor noise: < 0.02 px median."""
    layout, H, img = _synthetic_board(dictionary, squares, square_mm, marker_mm, px_per_mm, tilt,
                                      rot, noise_dn)
    w, h = img.shape[1], img.shape[0]
    det = detect_image(img, layout, image_index=3)

    ids, obj, corners_mm, _ = _board(layout)
    assert det.image_index == 3 and (det.width, det.height) == (w, h)
    assert sorted(det.marker_ids.tolist()) == sorted(ids.tolist()), det.warnings
    truth = {int(i): _apply(H, o) for i, o in zip(ids, obj)}
    err_m = np.concatenate([np.linalg.norm(c - truth[int(i)], axis=1)
                            for i, c in zip(det.marker_ids, det.marker_corners)])
    tol = 0.01 if noise_dn == 0 else 0.02
    assert np.median(err_m) < tol, np.median(err_m)
    assert np.percentile(err_m, 95) < 4 * tol
    # no pull towards the marker's centre (the L-corner bias of cornerSubPix)
    inward = np.concatenate([((c - truth[int(i)]) * (truth[int(i)].mean(0) - truth[int(i)])).sum(1)
                             / np.linalg.norm(truth[int(i)].mean(0) - truth[int(i)], axis=1)
                             for i, c in zip(det.marker_ids, det.marker_corners)])
    assert abs(np.median(inward)) < tol / 2
    # the centre is the diagonals' intersection of the refined corners
    true_centres = np.array([_diag(truth[int(i)]) for i in det.marker_ids])
    assert np.median(np.linalg.norm(det.marker_centres - true_centres, axis=1)) < tol

    assert len(det.corner_ids) >= 0.9 * len(corners_mm), det.warnings
    err_x = np.linalg.norm(det.corner_points - _apply(H, corners_mm[det.corner_ids]), axis=1)
    assert np.median(err_x) < tol / 2, np.median(err_x)
    assert err_x.max() < 2 * tol


def _diag(c):
    d1, d2 = c[2] - c[0], c[3] - c[1]
    s = np.linalg.solve(np.column_stack([d1, -d2]), c[1] - c[0])[0]
    return c[0] + s * d1


def test_opencv_subpix_is_biased_where_ours_is_not():
    """The reason for the edge-fit refinement: CORNER_REFINE_SUBPIX pulls the L-shaped corners
    of a marker inward (towards its centre) on the same synthetic image."""
    layout = TargetLayout(membrane_charuco=CharucoSheet(squares_x=5, squares_y=4, square_mm=10.0,
                                                        marker_mm=7.0))
    H = np.array([[7.0, 0.4, 40.0], [-0.3, 7.0, 35.0], [1e-4, 2e-4, 1.0]])
    img = _draw_board(layout, H, (520, 440))
    ids, obj, _, _ = _board(layout)
    truth = {int(i): _apply(H, o) for i, o in zip(ids, obj)}
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000)
    corners, cids, _ = cv2.aruco.ArucoDetector(d, p).detectMarkers(img)
    det = detect_image(img, layout)

    def inward(found):
        out = []
        for i, c in found:
            t = truth[int(i)]
            to_centre = t.mean(0) - t
            out += list(((np.reshape(c, (4, 2)) - t) * to_centre).sum(1)
                        / np.linalg.norm(to_centre, axis=1))
        return np.median(out)

    ours = inward(zip(det.marker_ids, det.marker_corners))
    theirs = inward(zip(np.ravel(cids), corners))
    assert abs(ours) < 0.01
    assert theirs > 0.1


class _Band:
    """A shear band across the flat sheet (board mm): points slip by ``slip·step(d)`` along the
    band, d the signed distance to its centre line, step a C² quintic over ±half_width. The slip
    is along the band, so d and the step are the same before and after: the inverse is exact."""

    def __init__(self, point, normal, slip_mm, half_width_mm):
        self.p = np.asarray(point, float)
        self.m = np.asarray(normal, float) / np.linalg.norm(normal)
        self.u = np.array([-self.m[1], self.m[0]])
        self.slip, self.w = slip_mm, half_width_mm

    def _offset(self, x, y):
        t = np.clip(((x - self.p[0]) * self.m[0] + (y - self.p[1]) * self.m[1] + self.w)
                    / (2 * self.w), 0.0, 1.0)
        return self.slip * t ** 3 * (10 - 15 * t + 6 * t * t)

    def shear(self, q):
        return q + self._offset(q[:, 0], q[:, 1])[:, None] * self.u

    def unshear(self, x, y):
        o = self._offset(x, y)
        return x - o * self.u[0], y - o * self.u[1]


def _draw_sheared_board(layout: TargetLayout, H: np.ndarray, size: tuple[int, int], band: _Band,
                        ss: int = 4, blur_px: float = 0.5, noise_dn: float = 1.0) -> np.ndarray:
    """As ``_draw_board``, the sheet sheared by ``band`` before the homography (vectorised)."""
    cs = layout.membrane_charuco
    ids, obj, _, bits = _board(layout)
    w, h = size
    s = cs.square_mm
    n = next(iter(bits.values())).shape[0]
    bit_mm = cs.marker_mm / n
    sq = np.floor(obj.mean(1) / s).astype(int)
    marker_at = np.full((cs.squares_y, cs.squares_x), -1)
    marker_at[sq[:, 1], sq[:, 0]] = np.arange(len(ids))
    parity = int(sq[0].sum()) % 2
    B = np.stack([bits[int(i)] for i in ids]).astype(float)
    Hi = np.linalg.inv(H)
    u = (np.arange(w * ss) + 0.5) / ss - 0.5
    refl = np.zeros((h, w))
    for r0 in range(0, h, 16):
        rows = np.arange(r0, min(r0 + 16, h))
        uu, vv = np.meshgrid(u, (rows[:, None] + (np.arange(ss) + 0.5) / ss - 0.5).ravel())
        p = np.stack([uu, vv, np.ones_like(uu)], -1) @ Hi.T
        x, y = band.unshear(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])
        i, j = np.floor(x / s).astype(int), np.floor(y / s).astype(int)
        on = (i >= 0) & (i < cs.squares_x) & (j >= 0) & (j < cs.squares_y)
        val = np.where(on, np.where((i + j) % 2 == parity, 1.0, 0.0), 1.0)
        k = np.where(on, marker_at[np.clip(j, 0, cs.squares_y - 1),
                                   np.clip(i, 0, cs.squares_x - 1)], -1)
        tl = obj[np.maximum(k, 0), 0]
        bi = np.floor((x - tl[..., 0]) / bit_mm).astype(int)
        bj = np.floor((y - tl[..., 1]) / bit_mm).astype(int)
        inside = (k >= 0) & (bi >= 0) & (bi < n) & (bj >= 0) & (bj < n)
        val[inside] = B[k[inside], bj[inside], bi[inside]]
        refl[rows] = val.reshape(len(rows), ss, w, ss).mean((1, 3))
    dn = cv2.GaussianBlur(20.0 + 200.0 * refl, (0, 0), blur_px)
    dn += np.random.default_rng(0).normal(0.0, noise_dn, dn.shape)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def test_corners_next_to_a_shear_band_are_found_where_the_markers_are_lost():
    """A shear band (0.6 mm slip over ±2 mm, as the sheared sand's) along a diagonal of the
    sheet, 3.5 mm beside a line of inner corners: the markers it crosses are lost and the long
    edge windows straddle it. The corners beside it (≤ 3.7 mm away) are still measured — from
    the X-corners round them, with short edge windows — within 0.03 px of their true image
    (the crossing of the sheared sheet's edges, exact here); the old refinement lost 7 of 20."""
    sheet = CharucoSheet(squares_x=6, squares_y=5, square_mm=10.22, marker_mm=7.6)
    layout = TargetLayout(dictionary="DICT_6X6_1000", membrane_charuco=sheet)
    ppm = 8.5
    w, h = int(6 * 10.22 * ppm * 1.2) + 30, int(5 * 10.22 * ppm * 1.2) + 30
    H = _homography(ppm, (0.0, 0.0), 0.001 / ppm * 5, 12.0)
    shift = np.array([w / 2, h / 2]) - _apply(H, np.array([[3 * 10.22, 2.5 * 10.22]]))[0]
    H = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]]) @ H
    diag = np.array([1.0, -1.0]) / np.sqrt(2)
    band = _Band(np.array([3 * 10.22, 2 * 10.22]) + 3.5 * diag, diag, 0.6, 2.0)
    img = _draw_sheared_board(layout, H, (w, h), band)
    det = detect_image(img, layout)

    _, _, corners_mm, _ = _board(layout)
    truth = _apply(H, band.shear(corners_mm))
    dist = np.abs((corners_mm - band.p) @ band.m)
    near = np.nonzero(dist < 4.0)[0]
    assert len(det.marker_ids) <= 10, "the band should cost the markers it crosses"
    assert any("markers dropped" in w for w in det.warnings)
    err = dict(zip(det.corner_ids.tolist(),
                   np.linalg.norm(det.corner_points - truth[det.corner_ids], axis=1)))
    found = [c for c in near if c in err]
    # the line's end corner (on the sheet's edge: too few neighbours) may stay lost
    assert len(found) >= len(near) - 1, (sorted(err), near.tolist())
    assert max(err[c] for c in found) < 0.03, {c: round(err[c], 4) for c in found}
    assert len(det.corner_ids) >= 19 and max(err.values()) < 0.05


def _draw_sheared_markers(ids, tl_mm, marker_mm, H, size, band: _Band, ss: int = 4,
                          blur_px: float = 0.6, noise_dn: float = 1.0) -> np.ndarray:
    """DICT_5X5 markers (top-left corners ``tl_mm``, sheet mm) on white, the sheet sheared by
    ``band`` and mapped by the homography H; area-sampled, blurred, noisy (8-bit)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000)
    n = int(d.markerSize) + 2
    B = np.stack([cv2.aruco.generateImageMarker(d, int(i), n) > 127 for i in ids]).astype(float)
    tl = np.asarray(tl_mm, float)
    w, h = size
    Hi = np.linalg.inv(H)
    u = (np.arange(w * ss) + 0.5) / ss - 0.5
    v = (np.arange(h * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    p = np.stack([uu, vv, np.ones_like(uu)], -1) @ Hi.T
    x, y = band.unshear(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])
    val = np.ones_like(x)
    for k in range(len(ids)):
        bi = np.floor((x - tl[k, 0]) / (marker_mm / n)).astype(int)
        bj = np.floor((y - tl[k, 1]) / (marker_mm / n)).astype(int)
        inside = (bi >= 0) & (bi < n) & (bj >= 0) & (bj < n)
        val[inside] = B[k, bj[inside], bi[inside]]
    refl = val.reshape(h, ss, w, ss).mean((1, 3))
    dn = cv2.GaussianBlur(20.0 + 200.0 * refl, (0, 0), blur_px)
    dn += np.random.default_rng(1).normal(0.0, noise_dn, dn.shape)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def test_marker_bent_by_a_shear_band_is_dropped():
    """A row of 6 mm markers (~48 px, as membrane markers at half resolution); a shear band
    (0.1 mm slip over ±2 mm) crosses the middle one, bending two of its edges into an S that
    a quadratic smooths over: the old refinement kept it with corners 0.28 and 0.36 px off
    (the same in every view, so no residual shows it). It must be dropped (the quartic's F
    test); the markers beside the band keep corners within 0.05 px."""
    from recon.markers import detect_markers_coarse, detector_parameters, refine_marker_corners
    ids = [3, 17, 42]
    marker_mm, ppm = 6.0, 8.0
    tl = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    H = _homography(ppm, (40.0, 40.0), 0.0005 / ppm * 5, 7.0)
    band = _Band((13.0, 3.0), (1.0, 0.3), 0.1, 2.0)
    img = _draw_sheared_markers(ids, tl, marker_mm, H, (300, 160), band)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000),
                                  detector_parameters())
    found, coarse = detect_markers_coarse(img, det)
    assert sorted(found.tolist()) == ids
    refined = refine_marker_corners(img, coarse, 7)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * marker_mm
    for i, q in zip(found, refined):
        k = ids.index(int(i))
        truth = _apply(H, band.shear(tl[k] + square))
        if k == 1:
            assert not np.isfinite(q).all(), np.linalg.norm(q - truth, axis=1)
        else:
            assert np.isfinite(q).all() and np.linalg.norm(q - truth, axis=1).max() < 0.05


# ----------------------------------------------------------------------------------------------
# 2. Rendered photo sets (skipped without /tmp/ds)
# ----------------------------------------------------------------------------------------------
def _set(name: str):
    d = DS / name
    if not (d / "truth.json").exists():
        pytest.skip(f"{d} not rendered")
    truth = json.loads((d / "truth.json").read_text())
    return d, truth


def _layout_for(name: str) -> TargetLayout:
    return TargetLayout(membrane_style="aruco" if name.startswith("aruco") else "charuco")


@pytest.mark.parametrize("name", ["charuco_q_d6", "aruco_q_d6", "charuco_h_d6"])
def test_rendered_ids_match_the_truth_groups(name):
    d, truth = _set(name)
    layout = _layout_for(name)
    groups = {g: set(ids) for g, ids in layout.ids_by_group().items()}
    counts = {g: [] for g in groups}
    for im in truth["images"][:3]:
        det = detect_image(cv2.imread(str(d / im["file"]), cv2.IMREAD_GRAYSCALE), layout)
        assert det.ignored_ids == () and det.duplicate_ids == ()
        ids = det.marker_ids.tolist()
        assert len(set(ids)) == len(ids)
        for i in ids:
            key = f"marker:{i}"
            assert key in truth["targets"]
            g = truth["targets"][key]["group"]
            assert i in groups[g]
        for g in groups:
            counts[g].append(sum(i in groups[g] for i in ids))
        assert len(set(det.corner_ids.tolist())) == len(det.corner_ids)
        assert all(f"corner:{c}" in truth["targets"] for c in det.corner_ids)
    print(name, "markers per group in 3 images:", counts)
    assert min(counts["membrane"]) >= 30 and min(counts["control"]) >= 8


def test_rendered_xcorners_agree_with_neighbouring_markers():
    """Each board corner is found once, next to a detected marker of its own, near the local
    prediction from the neighbouring markers (both where both are seen)."""
    d, truth = _set("charuco_q_d6")
    layout = _layout_for("charuco_q_d6")
    ids, obj, corners_mm, _ = _board(layout)
    square = layout.membrane_charuco.square_mm
    centres = obj.mean(1)
    pair, single = [], []
    for im in truth["images"][:4]:
        det = detect_image(cv2.imread(str(d / im["file"]), cv2.IMREAD_GRAYSCALE), layout)
        markers = det.markers()
        # markers dropped as bent (shear band) still predict their corners, unreported
        bent = {int(i) for w in det.warnings if "edge bends" in w
                for i in w.split("(ids ")[1].rstrip(")").split(", ")}
        assert len(det.corner_ids) >= 40, det.warnings
        for cid, p in zip(det.corner_ids, det.corner_points):
            near = np.nonzero(np.abs(np.linalg.norm(centres - corners_mm[cid], axis=1)
                                     - square / np.sqrt(2)) < 1e-3)[0]
            seen = [k for k in near if int(ids[k]) in markers]
            assert seen or bent & {int(ids[k]) for k in near}, \
                f"corner {cid} found without a neighbouring marker"
            if not seen:
                continue
            src = np.concatenate([obj[k] for k in seen])
            dst = np.concatenate([markers[int(ids[k])] for k in seen])
            Hk, _ = cv2.findHomography(src, dst, 0)
            pred = _apply(Hk, corners_mm[cid][None])[0]
            gap = np.linalg.norm(p - pred)
            (pair if len(seen) == 2 else single).append(gap)
    pair, single = np.array(pair), np.array(single)
    print(f"X-corner to local prediction: pair n={len(pair)} max {pair.max():.2f} px, "
          f"single n={len(single)} max {single.max():.2f} px")
    # the planar prediction itself is off by up to ~1.6 px here (curved, refracted, sheared
    # sheet); the pixels are checked against the truth in the Fermat test below
    assert len(pair) > 150 and np.median(pair) < 1.0 and pair.max() < 2.0
    assert single.max() < 3.0


@pytest.mark.parametrize("name,max_xc,max_mk", [("charuco_q_d0", 0.012, 0.15),
                                                ("charuco_h_d6", 0.02, 0.08)])
def test_rendered_pixels_match_fermat_projection(name, max_xc, max_mk):
    """Median pixel error against tests/fermat.py's independent projection of the true points
    through the cell (one image; marker corners on the membrane and X-corners)."""
    from tests import fermat as F
    d, truth = _set(name)
    layout = _layout_for(name)
    cell = F.Cell.from_truth(truth["cell"])
    im = truth["images"][0]
    cam = F.Camera.from_truth(truth["camera"], im)
    det = detect_image(cv2.imread(str(d / im["file"]), cv2.IMREAD_GRAYSCALE), layout)
    err_x = [np.linalg.norm(p - F.project(truth["targets"][f"corner:{c}"]["point"], "water",
                                          cam, cell))
             for c, p in zip(det.corner_ids, det.corner_points)]
    err_m = []
    for i, c in zip(det.marker_ids, det.marker_corners):
        t = truth["targets"][f"marker:{i}"]
        if t["group"] != "membrane":
            continue
        for k in range(0, 4, 2):   # two corners per marker keep the Fermat solves few
            err_m.append(np.linalg.norm(c[k] - F.project(t["corners"][k], t["medium"], cam,
                                                         cell)))
    err_x, err_m = np.array(err_x), np.array(err_m)
    err_x, err_m = err_x[np.isfinite(err_x)], err_m[np.isfinite(err_m)]
    print(name, f"X-corners n={len(err_x)} median {np.median(err_x):.4f} px; membrane marker "
          f"corners n={len(err_m)} median {np.median(err_m):.4f} px")
    assert len(err_x) >= 50 and np.median(err_x) < max_xc
    assert len(err_m) >= 40 and np.median(err_m) < max_mk


# ----------------------------------------------------------------------------------------------
# 3. CI: a small render, with a duplicated and a foreign marker pasted in
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_render(tmp_path_factory):
    from tests.fakes.render import render_photo_set
    from tests.fakes.world import default_world
    out = tmp_path_factory.mktemp("render015")
    world = default_world()
    path = render_photo_set(world, out, scale=0.15, stations=[0])
    truth = json.loads(Path(path).read_text())
    img = cv2.imread(str(out / truth["images"][0]["file"]), cv2.IMREAD_GRAYSCALE)
    return img, world.layout, truth


def _quiet_spot(img, size, avoid):
    """Top-left corner of the flattest size×size patch, away from the boxes in ``avoid``."""
    f = img.astype(np.float64)
    m = cv2.blur(f, (size, size))
    var = cv2.blur(f * f, (size, size)) - m * m
    var[:, : size // 2 + 1] = var[:, -size // 2 - 1:] = np.inf
    var[: size // 2 + 1] = var[-size // 2 - 1:] = np.inf
    for x0, y0, x1, y1 in avoid:
        var[max(y0 - size, 0):y1 + size, max(x0 - size, 0):x1 + size] = np.inf
    y, x = np.unravel_index(np.argmin(var), var.shape)
    return int(x - size // 2), int(y - size // 2)


def test_small_render_duplicates_rejected_and_foreign_ids_ignored(small_render):
    img, layout, truth = small_render
    det = detect_image(img, layout)
    assert isinstance(det, ImageDetections)
    assert len(det.marker_ids) >= 20 and len(det.corner_ids) >= 30, det.warnings
    assert det.duplicate_ids == () and det.ignored_ids == ()
    for i in det.marker_ids:
        assert f"marker:{i}" in truth["targets"]

    # paste the largest detected marker (with its white margin) a second time
    sizes = np.ptp(det.marker_corners, axis=1).max(1)
    k = int(np.argmax(sizes))
    dup_id = int(det.marker_ids[k])
    c = det.marker_corners[k]
    pad = int(np.ceil(sizes[k] / 7))
    x0, y0 = np.floor(c.min(0)).astype(int) - pad
    x1, y1 = np.ceil(c.max(0)).astype(int) + pad
    patch = img[y0:y1, x0:x1].copy()
    boxes = [(int(a[0]), int(a[1]), int(b[0]), int(b[1]))
             for a, b in zip(det.marker_corners.min(1), det.marker_corners.max(1))]
    edited = img.copy()
    px, py = _quiet_spot(img, max(patch.shape), boxes)
    edited[py:py + patch.shape[0], px:px + patch.shape[1]] = patch
    boxes.append((px, py, px + patch.shape[1], py + patch.shape[0]))

    # and a marker that is in the dictionary but not in the layout
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    foreign = 999
    assert all(foreign not in ids for ids in layout.ids_by_group().values())
    side = 42
    m = cv2.aruco.generateImageMarker(d, foreign, side)
    m = cv2.copyMakeBorder(m, 8, 8, 8, 8, cv2.BORDER_CONSTANT, value=235)
    fx, fy = _quiet_spot(edited, m.shape[0], boxes)
    edited[fy:fy + m.shape[0], fx:fx + m.shape[1]] = m

    det2 = detect_image(edited, layout, image_index=1)
    assert det2.duplicate_ids == (dup_id,)
    assert dup_id not in det2.marker_ids
    assert det2.ignored_ids == (foreign,)
    assert foreign not in det2.marker_ids
    # everything else is still found
    others = set(det.marker_ids.tolist()) - {dup_id}
    assert len(others - set(det2.marker_ids.tolist())) <= 2


def test_bgr_and_gray_give_the_same_detections(small_render):
    img, layout, _ = small_render
    a = detect_image(img, layout)
    b = detect_image(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), layout)
    assert np.array_equal(a.marker_ids, b.marker_ids)
    assert np.allclose(a.marker_corners, b.marker_corners)
    assert np.array_equal(a.corner_ids, b.corner_ids)


def test_image_without_targets_gives_empty_detections():
    det = detect_image(np.full((120, 160), 128, np.uint8), TargetLayout())
    assert len(det.marker_ids) == 0 and det.marker_corners.shape == (0, 4, 2)
    assert len(det.corner_ids) == 0 and det.corner_points.shape == (0, 2)


def test_xcorners_do_not_depend_on_a_prediction_two_pixels_off():
    """A single marker's homography misses its corner by 1.3–2.5 px at full resolution. Fed
    marker corners all 2 px off, one pass of the X-corner fit lands 0.03–0.1 px from the truth
    (the windows' exclusion round the crossing is misplaced); the second pass, centred on the
    crossing found (``RECENTRE_PX``), lands where an exact prediction does."""
    from recon.charuco_corners import (REACH, _marker_predictions, _refine, board_geometry,
                                       refine_charuco_corners)
    layout, H, img = _synthetic_board(*SYNTHETIC[0], noise_dn=0.0)
    ids, obj, corners_mm, _ = _board(layout)
    board = board_geometry(layout)
    exact = {int(i): _apply(H, o) for i, o in zip(ids, obj)}
    off = {i: c + np.array([1.6, -1.2]) for i, c in exact.items()}        # 2 px off
    got_exact = dict(zip(*refine_charuco_corners(img, board, exact)[:2]))
    got_off = dict(zip(*refine_charuco_corners(img, board, off)[:2]))
    cand, Hm, _, agree = _marker_predictions(board, off)
    one = _refine(img, board, cand, Hm, REACH, agree)
    # every corner found from the offset markers too (those one pass fails go to the retry)
    assert sorted(got_off) == sorted(got_exact) and len(got_exact) >= 0.9 * len(corners_mm)
    every = sorted(got_exact)
    truth = _apply(H, corners_mm[every])
    e_off = np.linalg.norm(np.array([got_off[c] for c in every]) - truth, axis=1)
    e_exact = np.linalg.norm(np.array([got_exact[c] for c in every]) - truth, axis=1)
    passed = [c for c in every if one.fine[list(cand).index(c)]]
    assert len(passed) >= 3
    e_one = np.linalg.norm(np.array([one.p[list(cand).index(c)] for c in passed])
                           - _apply(H, corners_mm[passed]), axis=1)
    print(f"\nX-corner error from predictions 2 px off: one pass (the {len(passed)} of "
          f"{len(every)} it keeps) median {np.median(e_one):.4f} max {e_one.max():.4f} px; the "
          f"product {np.median(e_off):.4f} / {e_off.max():.4f}; from exact predictions "
          f"{np.median(e_exact):.4f} / {e_exact.max():.4f}")
    assert np.median(e_one) > 3 * np.median(e_exact)        # the mechanism is there …
    assert np.median(e_off) < 1.5 * np.median(e_exact) + 0.002   # … and the product undoes it
    assert e_off.max() < 0.02
