"""PhotoModeler camera calibrations (the paper's Table 2) as OpenCV cameras.

Pure functions on small frozen dataclasses; the camera file is written by
``photosoil_lab/cmd_calibrate.py``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.camera import CameraModel

__all__ = ["PhotoModelerCamera", "camera_from_photomodeler"]


@dataclass(frozen=True)
class PhotoModelerCamera:
    """A PhotoModeler-style calibration (the paper's Table 2 and Eq. 1, 2, 29).

    Conventions assumed (PhotoModeler's help: "the principal point is relative to the upper-left
    corner of the image"; the paper's Eq. 1–2):
    - format coordinates x', y' in mm from the upper-left corner of the sensor (the outer corner
      of the top-left pixel), x' right, y' down: x' = (u + 0.5)·Fw/M, y' = (v + 0.5)·Fh/N for
      OpenCV pixel (u, v);
    - Eq. 29 acts on x = x' − Px and, by default, y = Py − y' (the photogrammetric y-up axis of
      Eq. 2); ``y_up=False`` takes y = y' − Py instead. Only the decentring terms depend on
      this: y-up is the same as y-down with P2 → −P2;
    - Eq. 29 is a correction, distorted → ideal, in mm: x_c = x + x(K1 r² + K2 r⁴) + P1(r² + 2x²)
      + 2 P2 x y, y_c = y + y(K1 r² + K2 r⁴) + P2(r² + 2y²) + 2 P1 x y, and the ideal image of a
      ray with direction (X, Y, Z) in the camera frame is x_c = f·X/Z (y likewise, in its axis).
    """

    f_mm: float
    format_w_mm: float
    format_h_mm: float
    width_px: int
    height_px: int
    px_mm: float
    py_mm: float
    K1: float = 0.0      # mm⁻²
    K2: float = 0.0      # mm⁻⁴
    P1: float = 0.0      # mm⁻¹
    P2: float = 0.0      # mm⁻¹
    y_up: bool = True

    def __post_init__(self) -> None:
        for name in ("f_mm", "format_w_mm", "format_h_mm", "width_px", "height_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected > 0")

    def correct_pixels(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted OpenCV pixels → ideal normalised coordinates (x right, y down), by Eq. 29."""
        x = (np.asarray(u, float) + 0.5) * self.format_w_mm / self.width_px - self.px_mm
        y = (np.asarray(v, float) + 0.5) * self.format_h_mm / self.height_px - self.py_mm
        sy = -1.0 if self.y_up else 1.0
        y = sy * y
        r2 = x * x + y * y
        radial = self.K1 * r2 + self.K2 * r2 * r2
        xc = x + x * radial + self.P1 * (r2 + 2 * x * x) + 2 * self.P2 * x * y
        yc = y + y * radial + self.P2 * (r2 + 2 * y * y) + 2 * self.P1 * x * y
        return xc / self.f_mm, sy * yc / self.f_mm

    def to_opencv(self, fit_k3: bool = True, grid: int = 81) -> tuple[CameraModel, float]:
        """The OpenCV camera closest to this one, and the largest disagreement over the frame (px).

        fx, fy, cx, cy follow exactly from f, the format and the principal point. OpenCV's model
        distorts ideal → distorted in normalised coordinates, the inverse direction of Eq. 29,
        and the inverse of a polynomial is not one of the same form; k1, k2, p1, p2 (and k3)
        are fitted by linear least squares, in pixels, so that OpenCV's distortion of the
        Eq. 29-corrected point of every pixel on a grid over the frame lands back on the pixel.
        For the paper's Table 2 the largest miss is ≈ 0.012 px (0.018 px without k3)."""
        M, N = self.width_px, self.height_px
        fx = self.f_mm * M / self.format_w_mm
        fy = self.f_mm * N / self.format_h_mm
        cx = self.px_mm * M / self.format_w_mm - 0.5
        cy = self.py_mm * N / self.format_h_mm - 0.5
        gx = np.linspace(-0.5, M - 0.5, grid)
        gy = np.linspace(-0.5, N - 0.5, max(int(grid * N / M), 9))
        u, v = (a.ravel() for a in np.meshgrid(gx, gy))
        xn, yn = self.correct_pixels(u, v)
        xd, yd = (u - cx) / fx, (v - cy) / fy
        r2 = xn * xn + yn * yn
        # OpenCV: xd − xn = xn(k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 xn yn + p2 (r² + 2 xn²), y likewise
        Ax = np.column_stack([xn * r2, xn * r2**2, 2 * xn * yn, r2 + 2 * xn * xn, xn * r2**3]) * fx
        Ay = np.column_stack([yn * r2, yn * r2**2, r2 + 2 * yn * yn, 2 * xn * yn, yn * r2**3]) * fy
        A = np.vstack([Ax, Ay])[:, :5 if fit_k3 else 4]
        b = np.concatenate([(xd - xn) * fx, (yd - yn) * fy])
        coef = np.linalg.lstsq(A, b, rcond=None)[0]
        k1, k2, p1, p2 = coef[:4]
        k3 = coef[4] if fit_k3 else 0.0
        camera = CameraModel(M, N, fx, fy, cx, cy, float(k1), float(k2), float(p1), float(p2),
                             float(k3))
        xd_hat, yd_hat = camera.distort_normalized(xn, yn)
        miss = np.hypot((xd_hat - xd) * fx, (yd_hat - yd) * fy)
        return camera, float(miss.max())


def camera_from_photomodeler(f_mm: float, format_w_mm: float, format_h_mm: float,
                             width_px: int, height_px: int, px_mm: float, py_mm: float,
                             K1: float = 0.0, K2: float = 0.0, P1: float = 0.0, P2: float = 0.0,
                             y_up: bool = True) -> CameraModel:
    """OpenCV camera from PhotoModeler parameters (see ``PhotoModelerCamera`` for conventions)."""
    return PhotoModelerCamera(f_mm, format_w_mm, format_h_mm, width_px, height_px, px_mm, py_mm,
                              K1, K2, P1, P2, y_up).to_opencv()[0]
