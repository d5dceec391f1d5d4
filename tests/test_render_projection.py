"""Independent check of the photo renderer: what the image shows vs Fermat's principle.

Part 1 specifies the independent projector (tests/fermat.py) on its own; part 2 the image
measurement on synthetic images with known answers; part 3 renders photos of the simulated
specimen through the cell and compares the measured image points with the Fermat projection of
the truth file. Run with ``pytest -s tests/test_render_projection.py`` to see the figures.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tests import fermat
from tests.fermat import Camera, Cell, Quadric


def _rng(seed=20240611):
    return np.random.default_rng(seed)  # each test draws its own, whatever runs before it


# ----------------------------------------------------------------------------------------------
# A synthetic rig for the projector's own tests (not the renderer's world)
# ----------------------------------------------------------------------------------------------
def _look_at(C, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    C = np.asarray(C, float)
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return R, -R @ C


def _cell(n=(1.0, 1.491, 1.333), A=-2e-5, B=3e-4, tilt=(0.01, -0.015, 0.3), origin=(1, -2, 3)):
    Rc = cv2.Rodrigues(np.array(tilt, float))[0]
    return Cell(np.array(origin, float), Rc, Quadric(A, B, 60.0 ** 2), Quadric(A, B, 50.0 ** 2),
                -160.0, 160.0, *n)


def _camera(C=(640.0, 90.0, 40.0), dist=(-0.08, 0.04, 2e-4, -1e-4, 0.01)):
    K = np.array([[5600.0, 0, 1231.5], [0, 5610.0, 815.5], [0, 0, 1]])
    R, t = _look_at(C)
    return Camera(K, np.array(dist, float), R, t, 2464, 1632)


def _water_points(cell, n, r_max=40.0, seed=1):
    rng = _rng(seed)
    r = r_max * np.sqrt(rng.uniform(0.05, 1.0, n))
    phi = rng.uniform(-1.2, 1.2, n)  # the side facing the camera, roughly
    z = rng.uniform(-60, 60, n)
    return cell.to_global(np.column_stack([r * np.cos(phi), r * np.sin(phi), z]))


# ----------------------------------------------------------------------------------------------
# Part 1: the projector
# ----------------------------------------------------------------------------------------------
def test_fermat_with_unit_indices_is_the_pinhole_projection():
    cell = _cell(n=(1.0, 1.0, 1.0))
    cam = _camera()
    for P in _water_points(cell, 20):
        path = fermat.fermat_path(P, cam.centre, cell)
        # start far from the answer too: the optimiser must still find the straight line
        x0 = (*fermat._phi_z(path.Q_in), *fermat._phi_z(path.Q_out))
        x0 = (x0[0] + 0.05, x0[1] - 3.0, x0[2] - 0.04, x0[3] + 4.0)
        path2 = fermat.fermat_path(P, cam.centre, cell, x0=x0)
        uv = cam.project_straight(cell.to_global(path2.Q_out))[0]
        assert np.allclose(uv, cam.project_straight(P)[0], atol=1e-7)
        assert np.allclose(fermat.project_water(P, cam, cell), cam.project_straight(P)[0],
                           atol=1e-7)
        assert path2.opl == pytest.approx(np.linalg.norm(cam.centre - P), abs=1e-9)


def test_fermat_optimum_obeys_snell_at_both_walls():
    cell = _cell()
    cam = _camera()
    worst = {}
    for P in _water_points(cell, 40):
        path = fermat.fermat_path(P, cam.centre, cell)
        res = fermat.snell_residuals(path, cell)
        assert res["transmits_0"] and res["transmits_1"]
        for k, v in res.items():
            if not k.startswith("transmits"):
                worst[k] = max(worst.get(k, 0.0), v)
        # perturbed start converges to the same path
        x0 = (*fermat._phi_z(path.Q_in), *fermat._phi_z(path.Q_out))
        path2 = fermat.fermat_path(P, cam.centre, cell,
                                   x0=(x0[0] + 0.02, x0[1] + 2, x0[2] - 0.02, x0[3] - 2))
        assert np.allclose(path2.Q_out, path.Q_out, atol=1e-9)
        assert path.last_step_mm < 1e-9
    print("\nworst Snell/surface residuals over 40 paths:",
          {k: f"{v:.1e}" for k, v in worst.items()})
    for k, v in worst.items():
        assert v < 1e-9, k


def test_fermat_is_a_minimum_of_the_optical_path():
    cell = _cell()
    cam = _camera()
    P = _water_points(cell, 1)[0]
    path = fermat.fermat_path(P, cam.centre, cell)
    r_ref = np.sqrt(cell.outer.C)
    p1, z1 = fermat._phi_z(path.Q_in)
    p2, z2 = fermat._phi_z(path.Q_out)
    x = np.array([r_ref * p1, z1, r_ref * p2, z2])
    Pl, Cl = cell.to_local(P), cell.to_local(cam.centre)
    f0 = fermat._opl_terms(x, Pl, Cl, cell, r_ref)[0]
    for dx in _rng().normal(0, 0.05, (50, 4)):
        assert fermat._opl_terms(x + dx, Pl, Cl, cell, r_ref)[0] > f0


def test_normal_incidence_on_the_axis_is_undeviated():
    # a point on a straight cell's axis seen from a camera in its cross-section plane: the
    # ray meets both walls normally, so refraction does not move its image
    cell = _cell(A=0.0, B=0.0, tilt=(0, 0, 0), origin=(0, 0, 0))
    cam = _camera(C=(650.0, 0.0, 25.0))
    P = np.array([0.0, 0.0, 25.0])
    assert np.allclose(fermat.project_water(P, cam, cell), cam.project_straight(P)[0], atol=1e-9)


def test_refraction_magnifies_like_the_closed_form_for_a_flat_on_axis_view():
    # paraxial: an off-axis point seen through concentric cylinders appears farther off the
    # line of sight than the pinhole image of the true point; sign check of the whole chain
    cell = _cell(A=0.0, B=0.0, tilt=(0, 0, 0), origin=(0, 0, 0))
    cam = _camera(C=(650.0, 0.0, 0.0), dist=(0, 0, 0, 0, 0))
    P = np.array([0.0, 10.0, 0.0])
    uv_w = fermat.project_water(P, cam, cell)
    uv_s = cam.project_straight(P)[0]
    c = cam.K[0, 2]
    assert abs(uv_w[0] - c) > abs(uv_s[0] - c) > 0


def test_invisible_points_give_nan_or_raise():
    cell = _cell()
    cam = _camera()
    # behind the camera (in air, clear of the cell)
    behind = cam.centre + 100.0 * (cam.centre / np.linalg.norm(cam.centre))
    assert np.all(np.isnan(fermat.project_air(behind, cam, cell)))
    # in air on the far side of the cell: the line of sight crosses it
    far = -cam.centre * 0.3
    assert np.all(np.isnan(fermat.project_air(far, cam, cell)))
    # in air, clear of the cell: plain projection
    beside = cell.to_global([0.0, 0.0, 0.0]) + 150.0 * cam.R[0]
    assert np.allclose(fermat.project_air(beside, cam, cell), cam.project_straight(beside)[0])
    # a "water" point outside the inner wall is an error, said clearly
    with pytest.raises(ValueError, match="not inside the cell's inner wall"):
        fermat.fermat_path(cell.to_global([55.0, 0.0, 0.0]), cam.centre, cell)
    assert np.all(np.isnan(fermat.project_water(cell.to_global([55.0, 0, 0]), cam, cell)))
    # a camera inside the cell's axial range but looking from beyond the tube end
    cam_top = _camera(C=(0.0, 30.0, 900.0))
    assert np.all(np.isnan(fermat.project_water(cell.to_global([0, 0, 0.0]), cam_top, cell)))


# ----------------------------------------------------------------------------------------------
# Part 2: image measurement on synthetic images with a known answer
# ----------------------------------------------------------------------------------------------
def _render_planar(texture, tex_ppm, H_mm_to_norm, K, dist, x0, y0, w, h, ss=8):
    """Area-sampled image patch (w×h px, top-left pixel at full-image (x0, y0)) of a flat
    texture (tex_ppm texels per mm, texel (0,0) covering [0,1/ppm)² mm) through the plane's
    homography to normalized camera coordinates and the lens distortion."""
    jj, ii = np.meshgrid(np.arange(w * ss), np.arange(h * ss))
    u = x0 + (jj + 0.5) / ss - 0.5
    v = y0 + (ii + 0.5) / ss - 0.5
    uv = np.column_stack([u.ravel(), v.ravel()])
    xy = fermat.undistort_px(uv, K, dist) if np.any(dist) else (uv - K[:2, 2]) / np.diag(K)[:2]
    Hi = np.linalg.inv(H_mm_to_norm)
    p = np.column_stack([xy, np.ones(len(xy))]) @ Hi.T
    mm = p[:, :2] / p[:, 2:3]
    tx = (mm[:, 0] * tex_ppm - 0.5).reshape(u.shape).astype(np.float32)
    ty = (mm[:, 1] * tex_ppm - 0.5).reshape(u.shape).astype(np.float32)
    hi = cv2.remap(texture.astype(np.float32), tx, ty, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=255.0)
    return hi.reshape(h, ss, w, ss).mean(axis=(1, 3))


def _mm_to_px(pts_mm, H_mm_to_norm, K, dist):
    p = np.column_stack([pts_mm, np.ones(len(pts_mm))]) @ H_mm_to_norm.T
    return fermat._distort(p[:, :2] / p[:, 2:3], K, dist)


def _dark_light(img, dark=40.0, light=215.0):
    """Map a 0/255 texture rendering to a camera's range (as real prints never reach 0/255)."""
    return dark + (light - dark) * img / 255.0


@pytest.mark.parametrize("blur_noise", [False, True])
def test_xcorners_from_markers_on_a_synthetic_charuco(blur_noise):
    # sheet and image scale like the rendered photos' (≈7.7 px/mm, 1.4 mm white margins)
    geom = fermat.charuco_geometry(9, 7, 9.3725, 6.5, first_id=200)
    ppm = 40
    sq = int(round(9.3725 * ppm))
    tex = geom.board.generateImage((9 * sq, 7 * sq), marginSize=0, borderBits=1)
    tex_ppm = sq / 9.3725
    R = cv2.Rodrigues(np.array([0.25, -0.35, 0.05]))[0]
    t = np.array([0.3, -0.2, 650.0]) - R[:, :2] @ np.array([42.0, 33.0])
    H = np.column_stack([R[:, 0], R[:, 1], t]) / 650.0
    K = np.array([[5000.0, 0, 380.0], [0, 5000.0, 290.0], [0, 0, 1]])
    dist = np.zeros(5)
    img = _dark_light(_render_planar(tex, tex_ppm, H, K, dist, 0, 0, 760, 580, ss=6))
    if blur_noise:  # the renderer's optics blur and sensor noise
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.5)
        img = img + np.random.default_rng(3).normal(0.0, 1.5, img.shape)
    img8 = np.clip(np.round(img), 0, 255).astype(np.uint8)
    found = fermat.detect_markers(img8, fermat.aruco_detector())
    assert len(found) >= 25
    pred = fermat.predict_xcorners(geom, found)
    ids = sorted(pred)
    truth = _mm_to_px(geom.corners_mm[ids], H, K, dist)
    p0 = np.array([pred[i].uv for i in ids])
    lines = np.array([fermat.refine_xcorner_lines(img8, geom, i, pred[i]) for i in ids])
    sub = fermat.refine_xcorners(img8, p0, half_win=3)
    s0 = fermat.stats(np.linalg.norm(p0 - truth, axis=1))
    s1 = fermat.stats(np.linalg.norm(lines - truth, axis=1))
    s2 = fermat.stats(np.linalg.norm(sub - truth, axis=1))
    print(f"\nsynthetic ChArUco X-corners (blur+noise={blur_noise}): prediction median "
          f"{s0['median']:.3f} px; edge lines n={s1['n']} median {s1['median']:.4f} p95 "
          f"{s1['p95']:.4f} max {s1['max']:.4f}; cornerSubPix median {s2['median']:.4f} p95 "
          f"{s2['p95']:.4f} max {s2['max']:.4f} px")
    assert s1["n"] == len(ids) >= 30
    assert s1["median"] < 0.03 and s1["p95"] < 0.06
    # cornerSubPix is unbiased on average but carries sub-pixel-phase error on sharp images
    assert s2["median"] < 0.1


@pytest.mark.parametrize("distortion", [False, True])
def test_marker_corners_from_edge_lines_on_a_synthetic_marker(distortion):
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000)
    ppm, m_mm, pad_mm = 40, 10.0, 4.0
    mk = cv2.aruco.generateImageMarker(d, 17, int(m_mm * ppm), borderBits=1)
    tex = np.full((int((m_mm + 2 * pad_mm) * ppm),) * 2, 255, np.uint8)
    o = int(pad_mm * ppm)
    tex[o:o + mk.shape[0], o:o + mk.shape[1]] = mk
    K = np.array([[5600.0, 0, 1231.5], [0, 5600.0, 815.5], [0, 0, 1]])
    dist = np.array([-0.12, 0.08, 3e-4, -2e-4, 0.02]) if distortion else np.zeros(5)
    errs_sub, errs_line = [], []
    rng = _rng(17)
    for k in range(4):
        rvec = rng.normal(0, 0.35, 3)
        # patch near the image corner where distortion is strongest
        x0, y0, w, h = 1900, 1250, 140, 140
        xy_c = (np.array([x0 + w / 2, y0 + h / 2]) - K[:2, 2]) / np.diag(K)[:2]
        Z = 650.0
        R = cv2.Rodrigues(rvec)[0]
        centre_mm = np.array([m_mm / 2 + pad_mm] * 2)
        t = np.array([xy_c[0] * Z, xy_c[1] * Z, Z]) - R[:, :2] @ centre_mm
        t += rng.uniform(-0.3, 0.3, 3) * [1, 1, 0]
        H = np.column_stack([R[:, 0], R[:, 1], t]) / Z
        img = _dark_light(_render_planar(tex, ppm, H, K, dist, x0, y0, w, h, ss=5))
        img8 = np.round(img).astype(np.uint8)
        found = fermat.detect_markers(img8, fermat.aruco_detector())
        assert 17 in found
        truth = _mm_to_px(np.array([[0, 0], [m_mm, 0], [m_mm, m_mm], [0, m_mm]]) + pad_mm,
                          H, K, dist) - [x0, y0]
        sub = found[17]
        # the line fit works in full-image coordinates (distortion is about the principal point)
        line = fermat.refine_marker_lines(img8, sub, K - np.array([[0, 0, x0], [0, 0, y0],
                                                                   [0, 0, 0]]), dist)
        errs_sub += list(np.linalg.norm(sub - truth, axis=1))
        errs_line += list(np.linalg.norm(line - truth, axis=1))
    s1, s2 = fermat.stats(errs_sub), fermat.stats(errs_line)
    print(f"\nsynthetic marker corners (distortion={distortion}): CORNER_REFINE_SUBPIX median "
          f"{s1['median']:.3f} max {s1['max']:.3f} px; edge lines median {s2['median']:.4f} "
          f"max {s2['max']:.4f} px")
    assert s2["median"] < 0.02 and s2["max"] < 0.05


def test_undistort_round_trip():
    cam = _camera()
    uv = _rng().uniform([0, 0], [cam.width, cam.height], (200, 2))
    xy = fermat.undistort_px(uv, cam.K, cam.dist)
    assert np.max(np.abs(fermat._distort(xy, cam.K, cam.dist) - uv)) < 1e-8


# ----------------------------------------------------------------------------------------------
# Part 3: rendered photos vs the Fermat projection of the truth
# ----------------------------------------------------------------------------------------------
CHARUCO_STATIONS = [0, 31]  # camera 0 (z 25 mm) at 3°, camera 1 (z 112 mm) at 108°
ARUCO_STATIONS = [0]
REQ_MEDIAN_PX, REQ_P95_PX = 0.1, 0.3  # the requirement for the renderer
# image-only acceptance of a measurement (see the measurement functions)
MIN_SCALE_RATIO = 0.5  # X-corner: local foreshortening, min/max px-per-mm of the homography
MIN_MARKER_SIDE_PX = 30.0  # control marker: its black ring (1/7 side) must hold an edge window
MIN_CORNER_ANGLE_DEG = 60.0  # control marker: edges crossing steeply, or the corner slides


def _render(tmp_path_factory, layout, stations):
    from tests.fakes.render import render_photo_set
    from tests.fakes.world import default_world

    out = tmp_path_factory.mktemp(f"render_{layout}")
    world = default_world(layout=layout)
    truth_path = render_photo_set(world, out, scale=0.5, stations=stations, jpeg=False)
    truth = json.loads(truth_path.read_text())
    assert truth["format"] == "photosoil-truth/1"
    return truth, out


@pytest.fixture(scope="module")
def charuco_set(tmp_path_factory):
    return _render(tmp_path_factory, "charuco", CHARUCO_STATIONS)


@pytest.fixture(scope="module")
def aruco_set(tmp_path_factory):
    return _render(tmp_path_factory, "aruco", ARUCO_STATIONS)


def _load(truth, out, image):
    img = cv2.imread(str(out / image["file"]), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.ndim == 2 and img.dtype == np.uint8, image["file"]
    return img, Camera.from_truth(truth["camera"], image)


def _sheet_geometry(truth):
    lay = truth["layout"]
    ch = lay["charuco"]
    return fermat.charuco_geometry(ch["squares_x"], ch["squares_y"], ch["square_mm"],
                                   ch["marker_mm"], ch["first_id"], lay["dictionary"])


def _near_foreign_marker(p, radius, foreign_quads):
    """Is the disc (p, radius) within reach of a detected marker that is not on the sheet (a
    cell sticker in front of the membrane)? Each quad is grown by 40 % for its white border."""
    for q in foreign_quads:
        c = q.mean(0)
        grown = c + 1.4 * (q - c)
        if cv2.pointPolygonTest(grown.astype(np.float32), (float(p[0]), float(p[1])), True) \
                > -radius:
            return True
    return False


def measure_membrane_xcorners(truth, out):
    """Per image: X-corners found from the image alone, vs the Fermat projection of the truth."""
    geom = _sheet_geometry(truth)
    cell = Cell.from_truth(truth["cell"])
    sheet_ids = set(int(i) for i in geom.marker_ids)
    det = fermat.aruco_detector(truth["layout"]["dictionary"])
    rows = []
    counts = {"predicted": 0, "foreshortened": 0, "sticker": 0, "edge_fit": 0, "kept": 0}
    for image in truth["images"]:
        img, cam = _load(truth, out, image)
        found = fermat.detect_markers(img, det)
        sheet = {i: c for i, c in found.items() if i in sheet_ids}
        foreign = [c for i, c in found.items() if i not in sheet_ids]
        preds = fermat.predict_xcorners(geom, sheet)
        counts["predicted"] += len(preds)
        for cid, pred in sorted(preds.items()):
            if pred.scale[0] / pred.scale[1] < MIN_SCALE_RATIO:
                counts["foreshortened"] += 1
                continue
            if _near_foreign_marker(pred.uv, 0.7 * geom.square_mm * pred.scale[1], foreign):
                counts["sticker"] += 1
                continue
            p_lines = fermat.refine_xcorner_lines(img, geom, cid, pred)
            if not np.all(np.isfinite(p_lines)):
                counts["edge_fit"] += 1
                continue
            p_sub = fermat.refine_xcorners(img, [pred.uv], half_win=3)[0]
            t = truth["targets"][f"corner:{cid}"]
            assert t["medium"] == "water" and t["group"] == "membrane"
            uv = fermat.project(np.asarray(t["point"], float), "water", cam, cell)
            if not np.all(np.isfinite(uv)):
                continue
            counts["kept"] += 1
            rows.append((image["file"], cid, uv, p_lines, p_sub, pred.uv))
    return rows, counts


def _corner_angles(c):
    out = []
    for k in range(4):
        a, b = c[(k - 1) % 4] - c[k], c[(k + 1) % 4] - c[k]
        out.append(np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))))
    return np.array(out)


def measure_control_corners(truth, out):
    """Per image: control-marker corners (in air) vs the pinhole projection of the truth."""
    cell = Cell.from_truth(truth["cell"])
    det = fermat.aruco_detector(truth["layout"]["dictionary"])
    rows = []
    counts = {"detected": 0, "through_cell": 0, "oblique": 0, "edge_fit": 0, "kept": 0}
    for image in truth["images"]:
        img, cam = _load(truth, out, image)
        for i, c in sorted(fermat.detect_markers(img, det).items()):
            t = truth["targets"].get(f"marker:{i}")
            if t is None or t["group"] != "control":
                continue
            assert t["medium"] == "air"
            counts["detected"] += 1
            X = np.asarray(t["corners"], float)
            uv = np.array([fermat.project(x, "air", cam, cell) for x in X])
            if not np.all(np.isfinite(uv)):
                counts["through_cell"] += 1  # refracted: never an in-air observation
                continue
            sides = [np.linalg.norm(c[k] - c[(k + 1) % 4]) for k in range(4)]
            if min(sides) < MIN_MARKER_SIDE_PX or _corner_angles(c).min() < MIN_CORNER_ANGLE_DEG:
                counts["oblique"] += 1
                continue
            lines = fermat.refine_marker_lines(img, c, cam.K, cam.dist)
            if not np.all(np.isfinite(lines)):
                counts["edge_fit"] += 1
                continue
            counts["kept"] += 1
            rows.append((image["file"], i, uv, lines, c))
    return rows, counts


def _fmt(s):
    return (f"n={s['n']} median={s['median']:.4f} p95={s['p95']:.4f} max={s['max']:.4f} px")


@pytest.mark.timeout(600)
def test_truth_sheet_ids_follow_the_opencv_charuco_board(charuco_set):
    # the truth's corner ids and marker ids must describe the same sheet as cv2's CharucoBoard,
    # or the X-corner comparison below would pair the wrong points
    truth, _ = charuco_set
    geom = _sheet_geometry(truth)
    tg = truth["targets"]
    s = geom.square_mm
    n = 0
    for cid, (ia, ib) in geom.diagonal_markers.items():
        P = np.asarray(tg[f"corner:{cid}"]["point"], float)
        for i in (ia, ib):
            d = np.linalg.norm(np.asarray(tg[f"marker:{i}"]["centre"], float) - P)
            assert d == pytest.approx(s / np.sqrt(2), abs=0.05 * s), (cid, i)
            n += 1
    assert n >= 2 * 200


@pytest.mark.timeout(600)
def test_membrane_xcorners_in_the_image_match_fermat(charuco_set):
    truth, out = charuco_set
    rows, counts = measure_membrane_xcorners(truth, out)
    uv = np.array([r[2] for r in rows])
    e_lines = np.linalg.norm(np.array([r[3] for r in rows]) - uv, axis=1)
    e_sub = np.linalg.norm(np.array([r[4] for r in rows]) - uv, axis=1)
    e_pred = np.linalg.norm(np.array([r[5] for r in rows]) - uv, axis=1)
    s_lines, s_sub, s_pred = fermat.stats(e_lines), fermat.stats(e_sub), fermat.stats(e_pred)
    print(f"\nmembrane X-corners, {len(truth['images'])} images, counts {counts}")
    print(f"  edge-line crossing (asserted): {_fmt(s_lines)}")
    print(f"  cv2.cornerSubPix (±3 px):      {_fmt(s_sub)}")
    print(f"  marker-homography prediction:  {_fmt(s_pred)}")
    mean = (np.array([r[3] for r in rows]) - uv).mean(0)
    print(f"  mean offset (image − Fermat) {mean[0]:+.4f}, {mean[1]:+.4f} px")
    files = np.array([r[0] for r in rows])
    for f in sorted(set(files)):
        print(f"  {f}: edge lines {_fmt(fermat.stats(e_lines[files == f]))}")
    assert counts["kept"] >= 60
    assert s_lines["median"] <= REQ_MEDIAN_PX and s_lines["p95"] <= REQ_P95_PX


@pytest.mark.timeout(600)
def test_control_corners_in_the_image_match_projection(charuco_set):
    truth, out = charuco_set
    rows, counts = measure_control_corners(truth, out)
    uv = np.vstack([r[2] for r in rows])
    e_lines = np.linalg.norm(np.vstack([r[3] for r in rows]) - uv, axis=1)
    e_sub = np.linalg.norm(np.vstack([r[4] for r in rows]) - uv, axis=1)
    s_lines, s_sub = fermat.stats(e_lines), fermat.stats(e_sub)
    print(f"\ncontrol-marker corners, {len(truth['images'])} images, marker counts {counts}")
    print(f"  edge lines (asserted):        {_fmt(s_lines)}")
    print(f"  CORNER_REFINE_SUBPIX (L-bias): {_fmt(s_sub)}")
    files = np.repeat([r[0] for r in rows], 4)
    for f in sorted(set(files)):
        print(f"  {f}: edge lines {_fmt(fermat.stats(e_lines[files == f]))}")
    assert counts["kept"] >= 8
    assert s_lines["median"] <= REQ_MEDIAN_PX and s_lines["p95"] <= REQ_P95_PX


@pytest.mark.timeout(600)
def test_aruco_membrane_centre_bias_is_measured(aruco_set):
    """Marker centres (diagonal intersection of CORNER_REFINE_SUBPIX corners) vs the Fermat
    image of the true centre. A bias is expected (the corners' chord plane lies ~0.1 mm inside
    the curved membrane, and the L-corner refinement is biased): a figure, not a pass mark."""
    truth, out = aruco_set
    cell = Cell.from_truth(truth["cell"])
    det = fermat.aruco_detector(truth["layout"]["dictionary"])
    off_px, off_mm, geo_px, meas_px, corner_px = [], [], [], [], []
    for image in truth["images"]:
        img, cam = _load(truth, out, image)
        for i, c in sorted(fermat.detect_markers(img, det).items()):
            t = truth["targets"].get(f"marker:{i}")
            if t is None or t["group"] != "membrane":
                continue
            uv = fermat.project(np.asarray(t["centre"], float), "water", cam, cell)
            X = np.asarray(t["corners"], float)
            uvc = np.array([fermat.project(x, "water", cam, cell) for x in X])
            if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(uvc))):
                continue
            # local image scale of the marker, px per mm on the membrane
            scale = np.mean([np.linalg.norm(uvc[k] - uvc[(k + 1) % 4])
                             / np.linalg.norm(X[k] - X[(k + 1) % 4]) for k in range(4)])
            centre = fermat.diagonal_centre(c)
            d = centre - uv
            off_px.append(d)
            off_mm.append(np.linalg.norm(d) / scale)
            # split: geometry (diagonals of the Fermat-projected true corners vs the projected
            # true centre: chord-plane sagitta and non-projective refraction) and measurement
            # (detected corners vs projected true corners)
            geo_px.append(fermat.diagonal_centre(uvc) - uv)
            meas_px.append(centre - fermat.diagonal_centre(uvc))
            corner_px.append(np.linalg.norm(c - uvc, axis=1))
    off_px, geo_px, meas_px = np.array(off_px), np.array(geo_px), np.array(meas_px)
    mag = np.linalg.norm(off_px, axis=1)
    off_mm = np.array(off_mm)
    mean = off_px.mean(0)
    print(f"\nArUco membrane centres ({len(truth['images'])} image(s)): n={len(mag)}; |offset| "
          f"median {np.median(mag):.3f} mean {mag.mean():.3f} p95 {np.percentile(mag, 95):.3f}"
          f" px; mean offset vector ({mean[0]:+.3f}, {mean[1]:+.3f}) px; on the specimen "
          f"median {np.median(off_mm) * 1000:.0f} µm, mean {off_mm.mean() * 1000:.0f} µm")
    g, m = np.linalg.norm(geo_px, axis=1), np.linalg.norm(meas_px, axis=1)
    print(f"  of which geometry (projected true corners' diagonals − projected centre): median "
          f"{np.median(g):.3f} mean {g.mean():.3f} px; measurement (detected − projected "
          f"corners' diagonals): median {np.median(m):.3f} mean {m.mean():.3f} px; detected "
          f"corners vs projected true corners (L-corner bias): median "
          f"{np.median(np.concatenate(corner_px)):.3f} px")
    assert len(mag) > 20
