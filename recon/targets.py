"""Target layout: which coded targets exist, their ids, and the known geometry of some of them.

Groups (see method.md): ``control`` (load-frame posts, in air, known coordinates), ``cell``
(stickers on the outer cell wall, coordinates unknown), ``membrane`` (printed on the membrane:
an ArUco ring × column grid or a ChArUco-style sheet), ``pedestal`` and ``cap`` (one ring each at
a known offset from the specimen's end faces). Lengths in mm, angles in degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

DICTIONARY_SIZES = {
    "DICT_4X4_50": 50, "DICT_4X4_100": 100, "DICT_4X4_250": 250, "DICT_4X4_1000": 1000,
    "DICT_5X5_50": 50, "DICT_5X5_100": 100, "DICT_5X5_250": 250, "DICT_5X5_1000": 1000,
    "DICT_6X6_50": 50, "DICT_6X6_100": 100, "DICT_6X6_250": 250, "DICT_6X6_1000": 1000,
    "DICT_7X7_50": 50, "DICT_7X7_100": 100, "DICT_7X7_250": 250, "DICT_7X7_1000": 1000,
}


def check_dictionary(dictionary: str) -> int:
    """The number of markers in the OpenCV ArUco dictionary named ``dictionary``."""
    if dictionary not in DICTIONARY_SIZES:
        raise ValueError(f"dictionary = {dictionary!r}: expected one of "
                         + ", ".join(DICTIONARY_SIZES))
    return DICTIONARY_SIZES[dictionary]


class CharucoGeometry:
    """What an OpenCV ChArUco board is, for the membrane sheet and the calibration board alike.

    A base for frozen dataclasses with fields ``squares_x``, ``squares_y``, ``square_mm``,
    ``marker_mm`` and ``first_id``: squares_x × squares_y squares, a marker in each white one,
    marker k with id first_id + k (OpenCV ``CharucoBoard`` order).
    """

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    first_id: int

    def check_charuco_geometry(self, noun: str) -> None:
        """Raise ValueError unless this is a drawable board; ``noun`` names it in the message."""
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"{noun} of {self.squares_x}×{self.squares_y} squares: "
                             "expected at least 3×3")
        if not 0 < self.marker_mm < self.square_mm:
            raise ValueError(f"marker_mm = {self.marker_mm}: expected between 0 and square_mm "
                             f"({self.square_mm})")

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.n_markers)

    def cv_charuco_board(self, dictionary: str, legacy_pattern: bool = False):
        """This board as an OpenCV ``cv2.aruco.CharucoBoard`` with markers of ``dictionary``."""
        import cv2  # here, not at the top: the layout itself needs no OpenCV
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        ids = np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)
        board = cv2.aruco.CharucoBoard((int(self.squares_x), int(self.squares_y)),
                                       float(self.square_mm), float(self.marker_mm), d, ids)
        board.setLegacyPattern(bool(legacy_pattern))
        return board


@dataclass(frozen=True)
class ArucoGrid:
    """Markers printed on the membrane in rings × columns (heights on the unstretched membrane)."""

    rings: int = 11
    columns: int = 16
    marker_mm: float = 6.0
    first_id: int = 0
    z_first_mm: float = 8.0      # centre of ring 0 above the specimen's bottom end face
    z_last_mm: float = 129.0     # centre of the last ring
    theta0_deg: float = 0.0      # azimuth of column 0 in the specimen frame

    def __post_init__(self) -> None:
        if self.rings < 2 or self.columns < 3:
            raise ValueError(f"membrane grid {self.rings} rings × {self.columns} columns: "
                             "expected ≥ 2 rings and ≥ 3 columns")
        if self.marker_mm <= 0:
            raise ValueError(f"marker_mm = {self.marker_mm}: expected > 0")

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.rings * self.columns)

    def ring_heights_mm(self) -> np.ndarray:
        return np.linspace(self.z_first_mm, self.z_last_mm, self.rings)


@dataclass(frozen=True)
class CharucoSheet(CharucoGeometry):
    """A ChArUco board (OpenCV ``CharucoBoard`` geometry) that wraps the membrane once.

    The sheet's x axis runs round the specimen from the seam (increasing azimuth), its y axis
    downwards (OpenCV board convention), so board row 0 is at the top.
    """

    squares_x: int = 24
    squares_y: int = 14
    square_mm: float = 9.3725
    marker_mm: float = 6.5
    first_id: int = 0
    z_bottom_mm: float = 2.885   # bottom edge of the sheet above the specimen's bottom end face
    seam_deg: float = 0.0        # azimuth of the sheet's left edge in the specimen frame

    def __post_init__(self) -> None:
        self.check_charuco_geometry("sheet")

    @property
    def width_mm(self) -> float:
        return self.squares_x * self.square_mm

    @property
    def height_mm(self) -> float:
        return self.squares_y * self.square_mm


@dataclass(frozen=True)
class MarkerRing:
    """One ring of markers round the pedestal or the top cap."""

    count: int = 16
    marker_mm: float = 6.0
    first_id: int = 200
    offset_mm: float = 12.0  # centre distance from the end face (below it: pedestal; above: cap)
    theta0_deg: float = 0.0

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.count)


@dataclass(frozen=True)
class CellStickers:
    """Stickers on the outer cell wall: rings and vertical strips (tie points; positions unknown).

    Heights are global z (mm); azimuths in the cell's local frame. Strip stickers that would
    overlap a ring are left out; ``positions()`` is the one definition of what is stuck where.
    """

    first_id: int = 300
    marker_mm: float = 7.0
    ring_z_mm: tuple[float, ...] = (-22.0, 160.0)   # clear of the pedestal and cap rings
    per_ring: int = 48
    strips: int = 6
    strip_z_mm: tuple[float, float] = (-30.0, 170.0)
    per_strip: int = 16
    theta0_deg: float = 5.0

    def positions(self) -> list[tuple[int, float, float]]:
        """(id, azimuth °, z mm) of every sticker, ids consecutive from ``first_id``."""
        out: list[tuple[float, float]] = []
        for z in self.ring_z_mm:
            out += [(self.theta0_deg + 360.0 * k / self.per_ring, z) for k in range(self.per_ring)]
        clear = 1.5 * self.marker_mm
        for s in range(self.strips):
            theta = self.theta0_deg + 180.0 / self.per_ring + 360.0 * s / max(self.strips, 1)
            for z in np.linspace(self.strip_z_mm[0], self.strip_z_mm[1], self.per_strip):
                if all(abs(z - zr) > clear for zr in self.ring_z_mm):
                    out.append((theta, float(z)))
        return [(self.first_id + i, t, z) for i, (t, z) in enumerate(out)]

    @property
    def count(self) -> int:
        return len(self.positions())

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.count)


@dataclass(frozen=True)
class ControlPost:
    """A square load-frame post with a column of flat markers on each of its four faces.

    Markers on a face are numbered bottom to top, faces anticlockwise from the face whose
    outward normal is at ``rotation_deg`` from +x. Coordinates are known: they define the frame.
    """

    centre_mm: tuple[float, float] = (0.0, 140.0)
    width_mm: float = 30.0
    rotation_deg: float = 0.0
    marker_mm: float = 20.0
    z_mm: tuple[float, ...] = (-40.0, -10.0, 20.0, 50.0, 80.0, 110.0, 140.0, 170.0)
    first_id: int = 600

    @property
    def count(self) -> int:
        return 4 * len(self.z_mm)

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.count)

    def markers(self) -> dict[int, dict[str, np.ndarray]]:
        """id → {"centre", "normal", "right", "up", "corners" (4×3, OpenCV order)} in mm."""
        out = {}
        half = self.marker_mm / 2
        c = np.array([self.centre_mm[0], self.centre_mm[1]])
        for face in range(4):
            a = np.deg2rad(self.rotation_deg + 90.0 * face)
            normal = np.array([np.cos(a), np.sin(a), 0.0])
            right = np.array([-np.sin(a), np.cos(a), 0.0])   # viewer's right when facing the face
            up = np.array([0.0, 0.0, 1.0])
            for k, z in enumerate(self.z_mm):
                centre = np.array([c[0], c[1], z]) + normal * self.width_mm / 2
                corners = np.stack([centre - right * half + up * half, centre + right * half + up * half,
                                    centre + right * half - up * half, centre - right * half - up * half])
                out[self.first_id + face * len(self.z_mm) + k] = {
                    "centre": centre, "normal": normal, "right": right, "up": up, "corners": corners}
        return out


@dataclass(frozen=True)
class TargetLayout:
    dictionary: str = "DICT_5X5_1000"
    membrane_style: Literal["aruco", "charuco"] = "charuco"
    membrane_aruco: ArucoGrid = field(default_factory=ArucoGrid)
    membrane_charuco: CharucoSheet = field(default_factory=CharucoSheet)
    pedestal: MarkerRing = field(default_factory=MarkerRing)
    cap: MarkerRing = field(default_factory=lambda: MarkerRing(first_id=220))
    cell: CellStickers = field(default_factory=CellStickers)
    control: tuple[ControlPost, ...] = field(default_factory=lambda: (
        ControlPost(centre_mm=(0.0, 140.0), first_id=600),
        ControlPost(centre_mm=(0.0, -140.0), first_id=640)))

    def __post_init__(self) -> None:
        size = check_dictionary(self.dictionary)
        seen: dict[int, str] = {}
        for group, ids in self.ids_by_group().items():
            for i in ids:
                if i >= size or i < 0:
                    raise ValueError(f"{group} marker id {i} is outside {self.dictionary} (0–{size - 1})")
                if i in seen:
                    raise ValueError(f"marker id {i} is used by both {seen[i]} and {group}")
                seen[i] = group

    @property
    def membrane(self) -> ArucoGrid | CharucoSheet:
        return self.membrane_aruco if self.membrane_style == "aruco" else self.membrane_charuco

    def ids_by_group(self) -> dict[str, range | list[int]]:
        control: list[int] = [i for post in self.control for i in post.ids]
        return {"membrane": self.membrane.ids, "pedestal": self.pedestal.ids, "cap": self.cap.ids,
                "cell": self.cell.ids, "control": control}

    def control_markers(self) -> dict[int, dict[str, np.ndarray]]:
        out: dict[int, dict[str, np.ndarray]] = {}
        for post in self.control:
            out.update(post.markers())
        return out
