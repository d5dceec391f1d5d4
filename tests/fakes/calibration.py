"""A flat ChArUco calibration board in air, photographed by the true camera.

The board scene has the same ``trace``/``shade`` shape as the rig scene, so it goes through the
same pixel pipeline (footprints, edge supersampling, blur, noise). Board frame: OpenCV's
(x right, y down, z into the board), origin at the board's top-left corner, mm.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from recon.calibration import CalibrationBoard  # the printed board: product data, as CameraModel
from recon.camera import Pose
from tests.fakes.render import expose, render_reflectance, write_image
from tests.fakes.textures import CharucoTexture
from tests.fakes.world import rotation_vector
from tests.fakes.frames import rows_times

BOARD, BEYOND = 1, 0
TABLE_GREY = 0.35


class BoardScene:
    def __init__(self, board: CalibrationBoard, R_board: np.ndarray, t_board: np.ndarray):
        """Board → world: X = R_board @ x_board + t_board."""
        if board.legacy_pattern:
            raise ValueError("the simulated board is OpenCV's current CharucoBoard pattern; "
                             "legacy_pattern boards are not rendered")
        self.board = board
        self.R, self.t = R_board, t_board
        self.texture = CharucoTexture(board.squares_x, board.squares_y, board.square_mm,
                                      board.marker_mm, board.dictionary, board.first_id,
                                      outside=TABLE_GREY)

    def trace(self, o, d):
        ob = rows_times(o - self.t, self.R)
        db = rows_times(d, self.R)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -ob[:, 2] / db[:, 2]
        p = ob + s[:, None] * db
        ok = np.isfinite(s) & (s > 0)
        kind = np.where(ok, BOARD, BEYOND)
        return kind, np.full(len(o), -1), np.where(ok, p[:, 0], 0.0), np.where(ok, p[:, 1], 0.0)

    def shade(self, kind, row, a, b, ha, hb):
        v = np.full(len(kind), TABLE_GREY)
        m = kind == BOARD
        v[m] = self.texture.sample(a[m], b[m], ha[m], hb[m])
        return v


def board_poses(board: CalibrationBoard, n: int, distance_mm: float, seed: int = 3):
    """n varied board poses in front of a camera at the origin (camera frame = world frame)."""
    rng = np.random.default_rng(seed)
    w, h = board.squares_x * board.square_mm, board.squares_y * board.square_mm
    out = []
    for k in range(n):
        tilt = np.deg2rad([rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)])
        R = rotation_vector(tilt)
        centre = np.array([rng.uniform(-0.25, 0.25) * distance_mm * 0.45,
                           rng.uniform(-0.2, 0.2) * distance_mm * 0.3,
                           distance_mm * rng.uniform(0.85, 1.15)])
        t = centre - R @ np.array([w / 2, h / 2, 0.0])
        out.append((R, t))
    return out


def render_calibration_set(world, out_dir, n: int = 12, scale: float = 0.25,
                           board: CalibrationBoard = CalibrationBoard(),
                           distance_mm: float = 700.0) -> Path:
    """Photos of the board in air with the world's true camera; writes truth.json beside them."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    camera = world.camera_model().scaled(scale)
    identity = Pose(R=np.eye(3), t=np.zeros(3))
    rc = world.config.render
    images = []
    for k, (R, t) in enumerate(board_poses(board, n, distance_mm)):
        refl = render_reflectance(BoardScene(board, R, t), camera, identity, rc.supersample, rc.workers)
        name = f"calib_{k:02d}.png"
        write_image(out / name, expose(refl, rc, seed=1000 + k), None)
        images.append({"file": name, "R_board_to_camera": R.tolist(), "t_board_to_camera": t.tolist()})
    truth = {"format": "photosoil-calibration-truth/1", "scale": scale,
             "camera": {k: getattr(camera, k) for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                        "k1", "k2", "p1", "p2", "k3")},
             "board": vars(board), "images": images}
    path = out / "truth.json"
    path.write_text(json.dumps(truth, indent=1))
    return path
