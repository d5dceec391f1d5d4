"""The fitted membrane and soil surfaces: outer membrane radius, material map, soil radius.

Membrane thickness: incompressible, ``t = t0 / (λθ λz)`` (normal thickness), with
- λθ = r_in / R0: hoop stretch of the membrane's inner surface, R0 = the nominal initial soil
  radius, on which the membrane is assumed to sit unstretched. Taking the inner surface makes
  ``(r_out² − r_in²) λz`` equal to the unstretched annulus ``(R0 + t0)² − R0²`` up to O(t0²·ε),
  i.e. the exact incompressible shell; the outer-surface ratio r_out / (R0 + t0) would differ by
  2 t0 ε / R0 (≈ 1.4e-5 of the volume at ε = 5 %). r_in solves a quadratic (see
  ``SurfaceModel.soil_radius``).
- λz = (ds/dZ) · √(1 + r_s²): meridional stretch, ds/dZ from a smooth fit of the targets'
  heights s against their layout heights Z on the unstretched membrane (ring heights or sheet
  rows), anchored at Z = 0 and Z = H0 on the end faces (the platens hold the membrane). The
  shell's volume ∫∫ t·sec·r dθ ds then equals 2π R0 t0 H0, the unstretched membrane's, however
  the stretch is distributed: the volume depends on t0 and R0, not on the local λz (which only
  shapes the sections).
The soil surface is then ``r_in = r_out − t · sec`` at the same (θ, s), sec = 1 / (n · e_r): the
radial distance between two surfaces a normal distance t apart. Lengths mm, angles radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.specimen_geometry import EndFace
from recon.surface_basis import band_columns, evaluate, evaluate_grid


@dataclass(frozen=True)
class SurfaceModel:
    """The fitted membrane and soil surfaces in the specimen frame.

    Frame: global X = axis_point + ρ(cos θ e1 + sin θ e2) + s axis_dir; e1 is global x made
    perpendicular to the axis. s runs from s_bottom (pedestal top face on the axis) to s_top.
    """

    axis_point: np.ndarray
    axis_dir: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    knots: np.ndarray
    order: int
    coef: np.ndarray            # outer radius coefficients, (n_s · (2M+1),)
    map_knots: np.ndarray
    map_order: int
    map_coef: np.ndarray        # layout height Z(θ, s) of the membrane's material points
    bottom: EndFace
    top: EndFace
    R0_mm: float                # reference (unstretched inner) radius of the membrane
    t0_mm: float                # unstretched membrane thickness
    band: tuple[float, float, float, float] | None = None   # shear band (s0, gx, gy, half width)
    band_coef: tuple[float, float] = (0.0, 0.0)              # horizontal slip (x, y) of the part above

    # frame
    def to_frame(self, X: np.ndarray):
        """Global points (N × 3) → (θ, s, ρ)."""
        d = np.asarray(X, float) - self.axis_point
        x, y, s = d @ self.e1, d @ self.e2, d @ self.axis_dir
        return np.arctan2(y, x), s, np.hypot(x, y)

    def to_global(self, theta, s, rho) -> np.ndarray:
        theta, s, rho = np.broadcast_arrays(*(np.asarray(a, float) for a in (theta, s, rho)))
        return (self.axis_point + (rho * np.cos(theta))[..., None] * self.e1
                + (rho * np.sin(theta))[..., None] * self.e2 + s[..., None] * self.axis_dir)

    def end_plane_s(self, face: EndFace, theta, rho):
        """s of the end face's plane at (θ, ρ): s_c + ρ g(θ)."""
        n = face.normal
        dn = self.axis_dir @ n
        s_c = (face.centre - self.axis_point) @ n / dn
        g = -(np.cos(theta) * (self.e1 @ n) + np.sin(theta) * (self.e2 @ n)) / dn
        return s_c + rho * g, g

    @property
    def s_bottom(self) -> float:
        return float(self.end_plane_s(self.bottom, 0.0, 0.0)[0])

    @property
    def s_top(self) -> float:
        return float(self.end_plane_s(self.top, 0.0, 0.0)[0])

    # surfaces
    def outer_radius(self, theta, s, ds: int = 0, dth: int = 0) -> np.ndarray:
        """Outer membrane radius, or a derivative of its smooth part (the shear band's step is
        left out of derivatives: they serve the thickness and the marker correction, where the
        band's sharp transition is not resolved by the targets anyway)."""
        r = evaluate(theta, s, self.knots, self.order, self.coef, ds, dth)
        if self.band is None or ds or dth:
            return r
        cols = band_columns(theta, s, self.R0_mm + self.t0_mm, self.band)
        return r + cols @ np.asarray(self.band_coef)

    def axial_stretch(self, theta, s) -> np.ndarray:
        """ds/dZ: axis length per unit layout height of the membrane's material."""
        dZ = evaluate(theta, s, self.map_knots, self.map_order, self.map_coef, 1)
        return 1.0 / np.maximum(dZ, 1e-6)

    def outer_radius_grid(self, theta, s, ds: int = 0, dth: int = 0) -> np.ndarray:
        """``outer_radius`` on the grid s × θ (1-D arrays): (len(s), len(θ))."""
        r = evaluate_grid(theta, s, self.knots, self.order, self.coef, ds, dth)
        if self.band is None or ds or dth:
            return r
        T, S = np.meshgrid(theta, s)
        return r + band_columns(T, S, self.R0_mm + self.t0_mm, self.band) @ np.asarray(self.band_coef)

    def soil_radius_grid(self, theta, s) -> np.ndarray:
        """``soil_radius`` on the grid s × θ (1-D arrays): (len(s), len(θ))."""
        dZ = evaluate_grid(theta, s, self.map_knots, self.map_order, self.map_coef, 1)
        return self._inner_radius(self.outer_radius_grid(theta, s), self.outer_radius_grid(theta, s, ds=1),
                                  self.outer_radius_grid(theta, s, dth=1), 1.0 / np.maximum(dZ, 1e-6))

    def soil_radius(self, theta, s, with_thickness: bool = False):
        """Radius of the membrane's inner surface (the soil's), and optionally the thickness.

        r_in = r_out − sec·t with t = t0 R0 / (r_in λz): r_in² − r_out r_in + sec t0 R0/λz = 0.
        """
        return self._inner_radius(self.outer_radius(theta, s), self.outer_radius(theta, s, ds=1),
                                  self.outer_radius(theta, s, dth=1), self.axial_stretch(theta, s),
                                  with_thickness)

    def _inner_radius(self, r, r_s, r_t, stretch, with_thickness: bool = False):
        """``soil_radius`` from the outer radius, its s and θ derivatives and ds/dZ."""
        sec = np.sqrt(1.0 + r_s ** 2 + (r_t / r) ** 2)
        lam_z = stretch * np.sqrt(1.0 + r_s ** 2)
        q = sec * self.t0_mm * self.R0_mm / lam_z
        r_in = 0.5 * (r + np.sqrt(np.maximum(r * r - 4.0 * q, 0.0)))
        if with_thickness:
            return r_in, self.t0_mm * self.R0_mm / (r_in * lam_z)
        return r_in

    def outer_normal_curvature(self, theta, s):
        """Unit outward normals (N × 3, global) and the normal curvatures along θ and along s
        times |P_θ|² and |P_s|² (i.e. −L and −N of the second fundamental form)."""
        theta, s = np.asarray(theta, float).ravel(), np.asarray(s, float).ravel()
        r = self.outer_radius(theta, s)
        rt, rs = self.outer_radius(theta, s, dth=1), self.outer_radius(theta, s, ds=1)
        rtt, rss = self.outer_radius(theta, s, dth=2), self.outer_radius(theta, s, ds=2)
        c, sn = np.cos(theta), np.sin(theta)
        z = np.zeros_like(r)
        er, et = np.stack([c, sn, z], 1), np.stack([-sn, c, z], 1)
        ez = np.tile([0.0, 0.0, 1.0], (len(r), 1))
        P_t = rt[:, None] * er + r[:, None] * et
        P_s = rs[:, None] * er + ez
        P_tt = (rtt - r)[:, None] * er + (2 * rt)[:, None] * et
        P_ss = rss[:, None] * er
        n = np.cross(P_t, P_s)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        L, N = np.einsum("ij,ij->i", P_tt, n), np.einsum("ij,ij->i", P_ss, n)
        n_glob = n[:, :1] * self.e1 + n[:, 1:2] * self.e2 + n[:, 2:] * self.axis_dir
        return n_glob, -L, -N, np.linalg.norm(P_t, axis=1), np.linalg.norm(P_s, axis=1)
