"""The printed camera-calibration board: an OpenCV ChArUco board, its ids and corners.

Board frame: OpenCV's ``CharucoBoard`` (x right, y down, z into the board, origin at the board's
top-left corner), mm. The ChArUco rules it shares with the membrane sheet live in
``recon.targets.CharucoGeometry``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.targets import CharucoGeometry, check_dictionary

__all__ = ["CalibrationBoard"]


@dataclass(frozen=True)
class CalibrationBoard(CharucoGeometry):
    """A printed OpenCV ChArUco board: squares_x × squares_y squares, markers in the white ones."""

    squares_x: int = 11
    squares_y: int = 8
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_5X5_1000"
    first_id: int = 0              # marker k of the board has id first_id + k
    legacy_pattern: bool = False   # boards from OpenCV < 4.6 or calib.io with an even row count

    def __post_init__(self) -> None:
        self.check_charuco_geometry("board")
        size = check_dictionary(self.dictionary)
        last = self.first_id + self.n_markers - 1
        if self.first_id < 0 or last >= size:
            raise ValueError(f"marker ids {self.first_id}–{last} do not fit in {self.dictionary} "
                             f"(ids 0–{size - 1})")

    def describe(self) -> str:
        return (f"{self.squares_x}×{self.squares_y} squares of {self.square_mm:g} mm, markers "
                f"{self.marker_mm:g} mm, {self.dictionary} ids {self.ids.start}–{self.ids.stop - 1}"
                + (", legacy pattern" if self.legacy_pattern else ""))

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        return self.cv_charuco_board(self.dictionary, self.legacy_pattern)

    def corners_mm(self) -> np.ndarray:
        """(Nc, 2) inner chessboard corners in board order (= OpenCV ChArUco corner ids), mm."""
        return np.asarray(self.cv_board().getChessboardCorners(), float).reshape(-1, 3)[:, :2]
