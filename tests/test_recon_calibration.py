"""Camera calibration: ChArUco boards rendered with a known camera, and the PhotoModeler import.

The truth comes from the renderer (board poses and the camera in truth.json) or from the closed
form of the paper's Eq. 29, written out again here; nothing is compared with itself.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from photosoil_lab import cmd_calibrate
from photosoil_lab.cmd_calibrate import (CameraFileError, check_camera_size, read_camera_file,
                                         write_camera_file)
from photosoil_lab.config import load_config
from recon.calibration import (BoardDetection, CalibrationBoard, CalibrationError,
                               PhotoModelerCamera, calibrate_charuco, camera_from_photomodeler,
                               detect_board)
from recon.camera import CameraModel

CALIB_Q = Path("/tmp/ds/calib_q")
REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _load_set(directory: Path):
    truth = json.loads((directory / "truth.json").read_text())
    board = CalibrationBoard(**truth["board"])
    images = [cv2.imread(str(directory / im["file"]), cv2.IMREAD_GRAYSCALE)
              for im in truth["images"]]
    return truth, board, images


def _true_corners(truth, board, index, ids):
    """The true pixels of board corners ``ids`` in image ``index`` (OpenCV projection)."""
    cam = truth["camera"]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    dist = np.array([cam[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    im = truth["images"][index]
    P = np.column_stack([board.corners_mm()[ids], np.zeros(len(ids))])
    uv, _ = cv2.projectPoints(P, cv2.Rodrigues(np.array(im["R_board_to_camera"]))[0],
                              np.array(im["t_board_to_camera"]), K, dist)
    return uv.reshape(-1, 2)


def _corner_errors(truth, board, detections):
    return np.concatenate([
        np.linalg.norm(d.corner_points - _true_corners(truth, board, k, d.corner_ids), axis=1)
        for k, d in enumerate(detections)])


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="photosoil")
    cmd_calibrate.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def ci_set(tmp_path_factory):
    """10 board photos at 0.15 of full resolution (739 × 490 px), rendered in ~4 s."""
    from tests.fakes.calibration import render_calibration_set
    from tests.fakes.world import default_world

    out = tmp_path_factory.mktemp("calib")
    render_calibration_set(default_world(), out, n=10, scale=0.15)
    truth, board, images = _load_set(out)
    detections = [detect_board(img, board) for img in images]
    return out, truth, board, images, detections


# ----------------------------------------------------------------------------------------------
# calibration against the rendered truth
# ----------------------------------------------------------------------------------------------
@pytest.mark.skipif(not (CALIB_Q / "truth.json").exists(), reason="needs /tmp/ds/calib_q")
def test_quarter_resolution_boards_give_the_true_camera():
    truth, board, images = _load_set(CALIB_Q)
    cam = truth["camera"]
    detections = [detect_board(img, board) for img in images]
    err = _corner_errors(truth, board, detections)
    # edge-crossing corners: measured 0.010 px median, 0.023 px p95 (cornerSubPix: 0.043 / 0.11)
    assert np.median(err) < 0.02 and np.percentile(err, 95) < 0.05
    res = calibrate_charuco(detections, board, (cam["width"], cam["height"]))
    c = res.camera
    # measured: fx +0.006 %, fy +0.005 %, cx +0.05 px, cy +0.06 px, k1 +0.0001, RMS 0.012 px
    assert abs(c.fx / cam["fx"] - 1) < 1e-3
    assert abs(c.fy / cam["fy"] - 1) < 1e-3
    assert abs(c.cx - cam["cx"]) < 2.0 and abs(c.cy - cam["cy"]) < 2.0
    assert abs(c.k1 - cam["k1"]) < 0.01
    assert res.rms_px < 0.1
    assert res.outliers == () and res.n_images_used == len(images)


def test_rendered_boards_give_the_true_camera(ci_set):
    _, truth, board, _, detections = ci_set
    cam = truth["camera"]
    err = _corner_errors(truth, board, detections)
    assert np.median(err) < 0.04   # measured 0.027 px at this coarse scale
    res = calibrate_charuco(detections, board, (cam["width"], cam["height"]))
    c = res.camera
    # Ten boards at 739 × 490 px: OpenCV's covariance gives σ(fx) ≈ 0.03 %, σ(cx) ≈ 0.7 px,
    # σ(cy) ≈ 0.5 px, σ(k1) ≈ 0.002; the bounds are ≈ 3–4 σ (measured −0.008 %, +1.6 px,
    # −0.5 px, +0.001). fx is what scales every reconstruction, so it keeps the 0.1 % bound.
    assert abs(c.fx / cam["fx"] - 1) < 1e-3
    assert abs(c.fy / cam["fy"] - 1) < 1e-3
    assert abs(c.cx - cam["cx"]) < 3.0 and abs(c.cy - cam["cy"]) < 3.0
    assert abs(c.k1 - cam["k1"]) < 0.01
    assert res.rms_px < 0.1
    assert len(res.per_image_rms_px) == len(detections)
    assert all(p is not None for p in res.poses)
    # the recovered board poses are the rendered ones (distance within 0.2 %)
    for pose, im in zip(res.poses, truth["images"]):
        t_true = np.array(im["t_board_to_camera"])
        assert np.linalg.norm(pose.t - t_true) < 2e-3 * np.linalg.norm(t_true)


def test_a_bad_image_is_named_an_outlier_and_left_out(ci_set):
    _, truth, board, _, detections = ci_set
    cam = truth["camera"]
    rng = np.random.default_rng(7)
    bad = list(detections)
    d = bad[4]
    bad[4] = replace(d, corner_points=d.corner_points + rng.normal(0, 1.0, d.corner_points.shape))
    bad[6] = replace(bad[6], corner_ids=bad[6].corner_ids[:5], corner_points=bad[6].corner_points[:5])
    res = calibrate_charuco(bad, board, (cam["width"], cam["height"]))
    reasons = {o.index: o.reason for o in res.outliers}
    assert set(reasons) == {4, 6}
    assert "× median" in reasons[4] and "only 5 board corners" in reasons[6]
    assert res.n_images_used == 8 and res.poses[4] is None
    assert res.per_image_rms_px[4] > 0.5 and np.isnan(res.per_image_rms_px[6])
    assert abs(res.camera.fx / cam["fx"] - 1) < 1e-3 and res.rms_px < 0.1


def test_too_few_usable_images_is_an_error(ci_set):
    _, truth, board, _, detections = ci_set
    size = (truth["camera"]["width"], truth["camera"]["height"])
    with pytest.raises(CalibrationError, match=r"only 2 of 2 images are usable"):
        calibrate_charuco(detections[:2], board, size)
    empty = BoardDetection(np.zeros(0, int), np.zeros((0, 2)))
    with pytest.raises(CalibrationError, match=r"image 2: only 0 board corners"):
        calibrate_charuco([*detections[:2], empty], board, size)


def test_board_spec_is_validated():
    with pytest.raises(ValueError, match="marker_mm"):
        CalibrationBoard(square_mm=10, marker_mm=12)
    with pytest.raises(ValueError, match="do not fit in DICT_4X4_50"):
        CalibrationBoard(squares_y=10, dictionary="DICT_4X4_50")
    board = load_config(REPO / "config" / "calibration-board.toml", CalibrationBoard)
    assert board == CalibrationBoard()   # the example file describes the simulated board


# ----------------------------------------------------------------------------------------------
# PhotoModeler import (paper Table 2, Eq. 29)
# ----------------------------------------------------------------------------------------------
TABLE_2 = dict(f_mm=53.3864, format_w_mm=23.9982, format_h_mm=15.8961, width_px=4928,
               height_px=3264, px_mm=12.0865, py_mm=8.1022, K1=5.443e-5, K2=-2.266e-9,
               P1=-3.094e-6, P2=2.023e-6)


def _eq29_ideal_mm(u, v, p):
    """The paper's Eq. 1, 2 and 29 written out: OpenCV pixel → ideal image point (mm, y up)."""
    x = (u + 0.5) * p["format_w_mm"] / p["width_px"] - p["px_mm"]
    y = p["py_mm"] - (v + 0.5) * p["format_h_mm"] / p["height_px"]
    r2 = x**2 + y**2
    xc = x + x * (p["K1"] * r2 + p["K2"] * r2**2) + p["P1"] * (r2 + 2 * x**2) + 2 * p["P2"] * x * y
    yc = y + y * (p["K1"] * r2 + p["K2"] * r2**2) + p["P2"] * (r2 + 2 * y**2) + 2 * p["P1"] * x * y
    return xc, yc


def test_photomodeler_camera_reproduces_eq29_everywhere_in_the_frame():
    cam = camera_from_photomodeler(**TABLE_2)
    p = TABLE_2
    assert (cam.width, cam.height) == (4928, 3264)
    assert cam.fx == pytest.approx(p["f_mm"] * 4928 / p["format_w_mm"], rel=1e-12)
    assert cam.fy == pytest.approx(p["f_mm"] * 3264 / p["format_h_mm"], rel=1e-12)
    u, v = (a.ravel() for a in np.meshgrid(np.linspace(-0.5, 4927.5, 157),
                                           np.linspace(-0.5, 3263.5, 103)))
    xc, yc = _eq29_ideal_mm(u, v, p)
    # the ideal point is the image of the ray (xc, −yc, f) in OpenCV's camera frame (y down)
    uv = cam.project_camera_frame(np.column_stack([xc, -yc, np.full_like(xc, p["f_mm"])]))
    miss = np.hypot(uv[:, 0] - u, uv[:, 1] - v)
    assert miss.max() < 0.05          # measured 0.012 px
    # and the correction it stands for is real: tens of pixels at the corners
    ideal_px = np.column_stack([xc / p["f_mm"] * cam.fx + cam.cx, -yc / p["f_mm"] * cam.fy + cam.cy])
    assert np.hypot(*(ideal_px - np.column_stack([u, v])).T).max() > 20
    # the reported residual is the one measured here, to within the grids' difference
    _, reported = PhotoModelerCamera(**p).to_opencv()
    assert reported < 0.05 and reported == pytest.approx(miss.max(), abs=0.01)


def test_photomodeler_y_axis_convention_only_flips_the_decentring_term():
    up = camera_from_photomodeler(**TABLE_2)
    down = camera_from_photomodeler(**{**TABLE_2, "P2": -TABLE_2["P2"]}, y_up=False)
    for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
        assert getattr(down, k) == pytest.approx(getattr(up, k), rel=1e-9, abs=1e-15)


# ----------------------------------------------------------------------------------------------
# camera file and command line
# ----------------------------------------------------------------------------------------------
def test_camera_file_round_trip_and_clear_errors(tmp_path):
    cam = CameraModel(4928, 3264, 10962.5, 10962.4, 2475.3, 1623.8, -0.095, 0.14, 2e-4, -1.5e-4)
    path = write_camera_file(tmp_path / "camera.toml", cam, {
        "rms_px": 0.05, "n_images": 3, "per_image_rms_px": [0.04, float("nan"), 0.06],
        "outliers": [{"image": "b.png", "reason": "RMS 0.9 px > 3 × median 0.05 px"}],
        "date": "2025-01-01T00:00:00+00:00", "board": {"squares_x": 11, "dictionary": "D"}})
    back, meta = read_camera_file(path)
    assert back == cam
    assert meta["outliers"][0]["image"] == "b.png" and np.isnan(meta["per_image_rms_px"][1])
    with pytest.raises(CameraFileError, match="not a camera file"):
        read_camera_file(REPO / "config" / "calibration-board.toml")
    (tmp_path / "junk.toml").write_text("[camera\nfx=")
    with pytest.raises(CameraFileError, match="not a camera file"):
        read_camera_file(tmp_path / "junk.toml")
    with pytest.raises(CameraFileError,
                       match="camera file is for 4928×3264 px but the images are 2464×1632 px"):
        check_camera_size(back, 2464, 1632, str(path))
    check_camera_size(back, 4928, 3264)


def test_cli_imports_photomodeler(tmp_path, capsys):
    params = tmp_path / "pm.toml"
    params.write_text("\n".join(f"{k} = {v!r}" for k, v in TABLE_2.items()) + "\n")
    out = tmp_path / "camera.toml"
    assert _cli(["calibrate", "--from-photomodeler", str(params), "--out", str(out)]) == 0
    cam, meta = read_camera_file(out)
    assert cam == camera_from_photomodeler(**TABLE_2)
    assert meta["method"] == "photomodeler" and meta["fit_max_residual_px"] < 0.05
    assert "within" in capsys.readouterr().out
    # an existing camera file is not replaced by accident
    assert _cli(["calibrate", "--from-photomodeler", str(params), "--out", str(out)]) == 2
    assert "pass --force" in capsys.readouterr().err


def test_cli_calibrates_a_directory(ci_set, tmp_path, capsys):
    directory, truth, *_ = ci_set
    out = tmp_path / "camera.toml"
    board = REPO / "config" / "calibration-board.toml"
    assert _cli(["calibrate", str(directory), "--board", str(board), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "[10/10] calib_09.png" in text and "RMS" in text
    cam, meta = read_camera_file(out)
    assert abs(cam.fx / truth["camera"]["fx"] - 1) < 1e-3
    assert meta["n_images"] == 10 and len(meta["per_image_rms_px"]) == 10


@pytest.mark.parametrize("case, message", [
    ("two_images", "only 2 of 2 images are usable"),
    ("wrong_first_id", "no marker of the board"),
    ("wrong_dictionary", "no marker of the board"),
    ("unreadable", "cannot read the image"),
])
def test_cli_refuses_unusable_input_with_exit_2(ci_set, tmp_path, capsys, case, message):
    directory = ci_set[0]
    images = [str(directory / f"calib_0{k}.png") for k in range(3)]
    board = tmp_path / "board.toml"
    board.write_text((REPO / "config" / "calibration-board.toml").read_text())
    if case == "two_images":
        images = images[:2]
    elif case == "wrong_first_id":
        board.write_text(board.read_text().replace("first_id = 0", "first_id = 100"))
    elif case == "wrong_dictionary":
        board.write_text(board.read_text().replace("DICT_5X5_1000", "DICT_4X4_1000"))
    elif case == "unreadable":
        bad = tmp_path / "calib_99.png"
        bad.write_text("not an image")
        images.append(str(bad))
    rc = _cli(["calibrate", *images, "--board", str(board), "--out", str(tmp_path / "c.toml")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "c.toml").exists()
