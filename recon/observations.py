"""What one image shows: detected targets in pixel coordinates (the input of everything else).

Keys for targets are ``marker:<id>`` (an ArUco marker, measured at its centre) and
``corner:<id>`` (an inner chessboard corner of a ChArUco-style membrane sheet), so that marker
ids and board-corner ids can never collide.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def marker_key(marker_id: int) -> str:
    return f"marker:{int(marker_id)}"


def corner_key(corner_id: int) -> str:
    return f"corner:{int(corner_id)}"


@dataclass(frozen=True)
class ImageDetections:
    """Targets found in one image (pixels, OpenCV convention: top-left pixel centre = (0, 0))."""

    image_index: int
    width: int
    height: int
    marker_ids: np.ndarray          # (M,) int
    marker_corners: np.ndarray      # (M, 4, 2) sub-pixel corners, OpenCV detectMarkers order
    marker_centres: np.ndarray      # (M, 2) intersection of the corners' diagonals
    corner_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))     # (K,)
    corner_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2)
    ignored_ids: tuple[int, ...] = ()       # decoded ids that are not in the layout
    duplicate_ids: tuple[int, ...] = ()     # ids seen more than once in this image: rejected
    warnings: tuple[str, ...] = ()

    def markers(self) -> dict[int, np.ndarray]:
        """id → (4, 2) corners."""
        return {int(i): c for i, c in zip(self.marker_ids, self.marker_corners)}
