"""Camera model: OpenCV's pinhole + Brown distortion (fx, fy, cx, cy, k1, k2, p1, p2, k3).

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), x right, y down.
A pose maps world points into the camera frame: ``x_cam = R @ X + t`` (z forward, y down).
Distances in mm.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera at one image size (px)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size {self.width}x{self.height} px: expected positive")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths fx={self.fx}, fy={self.fy} px: expected positive")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """Distortion vector in OpenCV's order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    def scaled(self, scale: float) -> "CameraModel":
        """The same camera at an image size scaled by ``scale`` (0.5 = half resolution).

        Pixel centres stay consistent: a point at pixel u at full size is at (u + 0.5)·s − 0.5.
        """
        w = int(round(self.width * scale))
        h = int(round(self.height * scale))
        sx, sy = w / self.width, h / self.height
        return replace(self, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def distort_normalized(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal normalised coordinates → distorted normalised coordinates (Brown model)."""
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = xn * radial + 2.0 * self.p1 * xn * yn + self.p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + self.p1 * (r2 + 2.0 * yn * yn) + 2.0 * self.p2 * xn * yn
        return xd, yd

    def project_camera_frame(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame → (N, 2) pixel coordinates."""
        p = np.asarray(points_cam, dtype=float)
        xn = p[..., 0] / p[..., 2]
        yn = p[..., 1] / p[..., 2]
        xd, yd = self.distort_normalized(xn, yn)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)

    def pixel_to_normalized(self, u: np.ndarray, v: np.ndarray,
                            iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates → ideal normalised coordinates (inverse distortion, Newton steps).

        Converges to < 1e-10 for the mild distortion of photogrammetric lenses.
        """
        xd = (np.asarray(u, dtype=float) - self.cx) / self.fx
        yd = (np.asarray(v, dtype=float) - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            fx_ = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy_ = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d(radial)/d(r2)
            j11 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            x = x - (j22 * fx_ - j12 * fy_) / det
            y = y - (-j21 * fx_ + j11 * fy_) / det
        return x, y


@dataclass(frozen=True)
class Pose:
    """World → camera: x_cam = R @ X + t (R 3×3 rotation, t in mm)."""

    R: np.ndarray
    t: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates (mm)."""
        return -self.R.T @ self.t

    @staticmethod
    def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0, 0, 1.0])) -> "Pose":
        """A camera at ``centre`` looking at ``target``, image y axis down along −``up``."""
        centre = np.asarray(centre, float)
        z = np.asarray(target, float) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return Pose(R=R, t=-R @ centre)

    def project(self, camera: CameraModel, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points → (N, 2) pixels, assuming a straight line of sight (in air)."""
        pc = np.asarray(points_world, float) @ self.R.T + self.t
        return camera.project_camera_frame(pc)
