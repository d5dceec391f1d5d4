"""The renderer's own behaviour; its geometric accuracy is checked independently in
test_render_projection.py (Fermat) and here against OpenCV's calibration (in air)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from recon.calibration import CalibrationBoard
from tests.fakes.calibration import render_calibration_set
from tests.fakes.cell import refract
from tests.fakes.render import render_view, scene_of
from tests.fakes.scene import TIR
from tests.fakes.world import default_world


@pytest.mark.timeout(300)
def test_opencv_calibration_of_rendered_boards_recovers_the_true_camera(tmp_path):
    world = default_world()
    truth = json.loads(render_calibration_set(world, tmp_path, n=8, scale=0.2).read_text())
    b = CalibrationBoard()
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b.dictionary))
    board = cv2.aruco.CharucoBoard((b.squares_x, b.squares_y), b.square_mm, b.marker_mm, d)
    detector = cv2.aruco.CharucoDetector(board)
    obj, img_pts = [], []
    for im in truth["images"]:
        img = cv2.imread(str(tmp_path / im["file"]), cv2.IMREAD_GRAYSCALE)
        corners, ids, _, _ = detector.detectBoard(img)
        assert ids is not None and len(ids) > 30
        corners = cv2.cornerSubPix(img, corners, (3, 3), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
        o, i = board.matchImagePoints(corners, ids)
        obj.append(o)
        img_pts.append(i)
    c = truth["camera"]
    flags = cv2.CALIB_FIX_K3
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img_pts, (c["width"], c["height"]), None, None,
                                             flags=flags)
    assert rms < 0.1
    assert abs(K[0, 0] / c["fx"] - 1) < 2e-3 and abs(K[1, 1] / c["fy"] - 1) < 2e-3
    # the principal point is weakly fixed by 8 boards; the sharp check is the next one
    assert abs(K[0, 2] - c["cx"]) < 5.0 and abs(K[1, 2] - c["cy"]) < 5.0
    # with the TRUE camera, every board's corners reproject to where the image shows them,
    # and the board pose recovered from the image is the true one
    K_true = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    dist_true = np.array([c["k1"], c["k2"], c["p1"], c["p2"], c["k3"]])
    residuals = []
    for o, i, im in zip(obj, img_pts, truth["images"]):
        ok, rvec, tvec = cv2.solvePnP(o, i, K_true, dist_true, flags=cv2.SOLVEPNP_ITERATIVE)
        proj, _ = cv2.projectPoints(o, rvec, tvec, K_true, dist_true)
        residuals.append(np.linalg.norm(proj.reshape(-1, 2) - i.reshape(-1, 2), axis=1))
        R, _ = cv2.Rodrigues(rvec)
        assert np.linalg.norm(tvec.ravel() - np.array(im["t_board_to_camera"])) < 1.0   # mm at ~700 mm
        assert np.degrees(np.arccos(np.clip((np.trace(R.T @ np.array(im["R_board_to_camera"])) - 1) / 2, -1, 1))) < 0.1
    residuals = np.concatenate(residuals)
    assert np.median(residuals) < 0.06 and np.percentile(residuals, 95) < 0.15


def test_vector_snell_obeys_snells_law_and_reports_total_internal_reflection():
    rng = np.random.default_rng(1)
    i = rng.normal(size=(500, 3))
    i /= np.linalg.norm(i, axis=1, keepdims=True)
    n = np.tile([0.0, 0.0, 1.0], (500, 1))
    for n1, n2 in ((1.0, 1.491), (1.491, 1.333), (1.491, 1.0)):
        r, tir = refract(i, n, n1 / n2)
        sin_i = np.linalg.norm(np.cross(i, n), axis=1)
        sin_r = np.linalg.norm(np.cross(r, n), axis=1)
        ok = ~tir
        assert np.allclose(n1 * sin_i[ok], n2 * sin_r[ok], atol=1e-12)
        assert np.allclose(np.einsum("ij,ij->i", np.cross(i, n)[ok], r[ok]), 0, atol=1e-12)
        assert np.all(np.sign(r[ok, 2]) == np.sign(i[ok, 2]))   # transmitted, not reflected
        assert np.array_equal(tir, n1 * sin_i > n2 + 1e-15) or n1 < n2


def test_grazing_rays_at_the_cell_edge_stay_finite():
    # In a concentric tube n·r·sin(angle) is invariant, so grazing rays leave the wall at the
    # angle they entered: they pass through (no total internal reflection), and must come out
    # as finite texture coordinates on whatever lies behind.
    world = default_world()
    scene = scene_of(world)
    st = world.stations[0]
    pose = world.camera_pose(st.camera, st.azimuth_deg)
    # aim rays at points just inside the cell's apparent edge, all round
    c = pose.centre
    axis_pt = np.array([0.6, -0.4, 72.0])
    to_axis = axis_pt - c
    side = np.cross(to_axis, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    offsets = np.linspace(78.0, 82.5, 400)
    targets = axis_pt + offsets[:, None] * side
    d = targets - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kind, row, a, b = scene.trace(np.tile(c, (len(d), 1)), d)
    assert np.isfinite(a).all() and np.isfinite(b).all()
    assert not (kind == TIR).any()


@pytest.mark.timeout(120)
def test_a_rendered_view_shows_every_target_group_and_nothing_else():
    world = default_world()
    st = world.stations[2]
    img = render_view(world, world.camera_pose(st.camera, st.azimuth_deg), 0.25)
    assert img.dtype == np.uint8 and img.shape == (816, 1232)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, world.layout.dictionary))
    _, ids, _ = cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters()).detectMarkers(img)
    ids = set(ids.ravel().tolist())
    groups = world.layout.ids_by_group()
    found = {g: len(ids & set(v)) for g, v in groups.items()}
    assert found["membrane"] >= 30 and found["control"] >= 8 and found["cell"] >= 20
    assert found["pedestal"] >= 3 and found["cap"] >= 3
    known = set().union(*map(set, groups.values()))
    assert ids <= known


def test_renders_are_repeatable_and_noise_is_seeded():
    world = default_world()
    st = world.stations[0]
    pose = world.camera_pose(st.camera, st.azimuth_deg)
    a = render_view(world, pose, 0.05, seed=1)
    b = render_view(world, pose, 0.05, seed=1)
    c = render_view(world, pose, 0.05, seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.5 < np.abs(a.astype(float) - c).mean() < 3.0   # sensor noise ~1.5 DN


def test_the_camera_on_the_stage_sees_what_the_stage_points_at():
    from tests.fakes.clock import SimClock
    clock = SimClock(speed=None)
    world = default_world(clock=clock)
    before = world.render_current_view(scale=0.05)
    world.set_stage_target_deg(45.0)
    clock.advance(5.0)
    after = world.render_current_view(scale=0.05)
    assert before.shape == after.shape and np.abs(before.astype(float) - after).mean() > 5
