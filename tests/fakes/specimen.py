"""The specimen's true geometry at one instant: soil surface, membrane, pedestal, cap and ram.

Specimen frame: origin at the centre of the pedestal's top face, z along the specimen axis
(tilted and offset from the global frame by ``origin``/``R``). Lengths in mm, angles in radians.

The deformed shape is built in two steps, so that its volume is known exactly:
1. a *pre-shear* star-shaped body between z0 = 0 and z0 = Hb,
   ``r_soil(θ, z0) = R0 + (bulge + prep)·g(z0/Hb)·P(θ)``, g = sin²(πξ) (ends held by the platens),
   P(θ) = 1 + e2·cos 2(θ−φ2) + e3·cos 3(θ−φ3) (a little non-axisymmetry);
2. a shear band: points slip by ``slip·s(d)`` along a unit direction u lying in an inclined plane
   (normal m, ``d`` the signed distance to it, s a smooth step of width ``band_width``). Since
   u ⟂ m the map has Jacobian determinant exactly 1: the soil volume is that of the pre-shear
   body, integrated from the analytic surface.
Material points (targets) keep their azimuth Θ and their height scales uniformly, Z = z0·H0/Hb.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tests.fakes.frames import rows_times
from numpy.polynomial.legendre import leggauss


def integrate_volume(radius, z_lo: float, z_hi: float, n_theta: int = 96, n_z: int = 96) -> float:
    """Volume (mm³) of the star-shaped body {ρ ≤ radius(θ, z), z_lo ≤ z ≤ z_hi}.

    V = ∫∫ r²/2 dθ dz: Gauss–Legendre in z, the periodic trapezoid rule in θ (exact for
    trigonometric polynomials of degree < n_theta). ``radius`` takes broadcast arrays.
    """
    xg, wg = leggauss(n_z)
    z = 0.5 * (z_hi - z_lo) * xg + 0.5 * (z_hi + z_lo)
    theta = np.arange(n_theta) * (2 * np.pi / n_theta)
    r = radius(theta[None, :], z[:, None])
    per_z = 0.5 * np.mean(r * r, axis=1) * 2 * np.pi
    return float(0.5 * (z_hi - z_lo) * np.dot(wg, per_z))


def smooth_step(d: np.ndarray, half_width: float) -> np.ndarray:
    """0 below −half_width, 1 above +half_width, C² quintic between (compact support, so the
    band leaves the end faces exactly planar and the pedestal and cap exactly rigid)."""
    t = np.clip((d + half_width) / (2 * half_width), 0.0, 1.0)
    return t * t * t * (t * (6 * t - 15) + 10)


@dataclass(frozen=True)
class SpecimenGeometry:
    R0: float            # initial soil radius
    H0: float            # initial soil height
    t0: float            # unstretched membrane thickness
    Hb: float            # pre-shear height
    bulge: float         # barrel amplitude at mid-height (solved from the soil model's volume)
    prep: float          # imperfection from preparation, mm
    e2: float
    phi2: float
    e3: float
    phi3: float
    slip: float          # shear-band offset, mm
    band_point: np.ndarray   # a point of the band's plane (pre-shear specimen frame)
    band_normal: np.ndarray  # unit normal m
    band_slip_dir: np.ndarray  # unit u, u ⟂ m
    band_width: float    # half-width of the band (mm)
    origin: np.ndarray   # specimen-frame origin in global coordinates
    R: np.ndarray        # specimen → global rotation (columns = specimen axes)
    pedestal_radius: float
    pedestal_height: float
    cap_radius: float
    cap_height: float
    ram_radius: float

    # ---- pre-shear surface ------------------------------------------------------------
    def _P(self, theta):
        return 1.0 + self.e2 * np.cos(2 * (theta - self.phi2)) + self.e3 * np.cos(3 * (theta - self.phi3))

    def soil_radius(self, theta, z0):
        xi = np.clip(z0 / self.Hb, 0.0, 1.0)
        return self.R0 + (self.bulge + self.prep) * np.sin(np.pi * xi) ** 2 * self._P(theta)

    def soil_radius_dz(self, theta, z0):
        xi = np.clip(z0 / self.Hb, 0.0, 1.0)
        return (self.bulge + self.prep) * np.pi / self.Hb * np.sin(2 * np.pi * xi) * self._P(theta)

    def membrane_thickness(self, theta, z0):
        """Normal thickness (mm) of the incompressible membrane: t0 / (λθ · λz)."""
        r = self.soil_radius(theta, z0)
        rz = self.soil_radius_dz(theta, z0)
        lam_theta = r / self.R0
        lam_z = (self.Hb / self.H0) * np.sqrt(1.0 + rz * rz)
        return self.t0 / (lam_theta * lam_z)

    def membrane_radius(self, theta, z0):
        """Radius of the membrane's outer surface (where the targets are printed)."""
        rz = self.soil_radius_dz(theta, z0)
        return self.soil_radius(theta, z0) + self.membrane_thickness(theta, z0) * np.sqrt(1.0 + rz * rz)

    # ---- shear band ---------------------------------------------------------------------
    def _band_offset(self, p):
        d = (p - self.band_point) @ self.band_normal
        return (self.slip * smooth_step(d, self.band_width))[..., None] * self.band_slip_dir

    def shear(self, p0):
        """Pre-shear → deformed point (specimen frame). d is invariant because u ⟂ m."""
        return p0 + self._band_offset(p0)

    def unshear(self, p):
        return p - self._band_offset(p)

    @property
    def height(self) -> float:
        """Deformed height: distance from pedestal top to the (translated) cap's bottom face."""
        return self.Hb + self.slip * float(self.band_slip_dir[2])

    @property
    def lipschitz(self) -> float:
        """Bound on |∇F| of the implicit function, for safe sphere tracing."""
        shear_gain = 1.0 + self.slip * 1.875 / (2.0 * self.band_width)
        slope = abs(self.bulge + self.prep) * np.pi / self.Hb * (1 + abs(self.e2) + abs(self.e3))
        ang = abs(self.bulge + self.prep) * (2 * abs(self.e2) + 3 * abs(self.e3)) / self.R0
        return 1.05 * shear_gain * np.sqrt(1 + slope ** 2 + ang ** 2)

    @property
    def bounding_radius(self) -> float:
        return max(self.pedestal_radius, self.cap_radius,
                   self.R0 + abs(self.bulge + self.prep) * (1 + abs(self.e2) + abs(self.e3)) + 2 * self.t0
                   ) + abs(self.slip) + 0.5

    # ---- frames -------------------------------------------------------------------------
    def to_global(self, p):
        return rows_times(p, self.R.T) + self.origin

    def to_specimen(self, x):
        return rows_times(x - self.origin, self.R)

    def dir_to_specimen(self, d):
        return rows_times(d, self.R)

    # ---- material points ----------------------------------------------------------------
    def membrane_point(self, Theta, Z):
        """Global position of the material point (Θ, Z) of the membrane's outer surface."""
        Theta = np.asarray(Theta, float)
        z0 = np.asarray(Z, float) * (self.Hb / self.H0)
        r = self.membrane_radius(Theta, z0)
        p0 = np.stack([r * np.cos(Theta), r * np.sin(Theta), z0 + 0 * r], axis=-1)
        return self.to_global(self.shear(p0))

    def rigid_point(self, part: str, theta, z_rel, radius=None):
        """Global point on the pedestal ('pedestal', z_rel below its top face, mm) or the cap
        ('cap', z_rel above its bottom face)."""
        theta = np.asarray(theta, float)
        if part == "pedestal":
            r, z0 = self.pedestal_radius, -np.asarray(z_rel, float)
        else:
            r, z0 = self.cap_radius, self.Hb + np.asarray(z_rel, float)
        r = r if radius is None else radius
        p0 = np.stack([r * np.cos(theta), r * np.sin(theta), z0 + 0 * theta], axis=-1)
        return self.to_global(self.shear(p0))

    # ---- the solid, as an implicit function (negative inside) ---------------------------
    PARTS = ("membrane", "pedestal", "cap", "ram")

    def _membrane_radius_xy(self, cx, sx, z0):
        """membrane_radius from cos θ, sin θ (no trigonometric calls: the tracing loop)."""
        c2, s2 = cx * cx - sx * sx, 2 * cx * sx
        c3, s3 = cx * (4 * cx * cx - 3), sx * (3 - 4 * sx * sx)
        P = (1.0 + self.e2 * (c2 * np.cos(2 * self.phi2) + s2 * np.sin(2 * self.phi2))
             + self.e3 * (c3 * np.cos(3 * self.phi3) + s3 * np.sin(3 * self.phi3)))
        amp = (self.bulge + self.prep) * P
        xi = np.clip(z0 * (1.0 / self.Hb), 0.0, 1.0)
        sn = np.sin(np.pi * xi)
        cs = np.cos(np.pi * xi)
        r = self.R0 + amp * sn * sn
        rz = amp * (2 * np.pi / self.Hb) * sn * cs
        sec = np.sqrt(1.0 + rz * rz)
        t_n = self.t0 * self.R0 * self.H0 / (r * self.Hb * sec)
        return r + t_n * sec

    def implicit(self, p, want_part: bool = True):
        """F(p) < 0 inside the specimen assembly, p in the specimen frame (N, 3).

        Returns (F, part index into PARTS, pre-shear point); part and point only if asked."""
        p0 = self.unshear(p) if self.slip else p
        x, y, z0 = p0[:, 0], p0[:, 1], p0[:, 2]
        rho = np.sqrt(x * x + y * y)
        inv = 1.0 / np.maximum(rho, 1e-12)
        f_body = np.maximum(rho - self._membrane_radius_xy(x * inv, y * inv, z0),
                            np.maximum(-z0, z0 - self.Hb))
        f_ped = np.maximum(rho - self.pedestal_radius, np.maximum(z0, -z0 - self.pedestal_height))
        top = self.Hb + self.cap_height
        f_cap = np.maximum(rho - self.cap_radius, np.maximum(self.Hb - z0, z0 - top))
        f_ram = np.maximum(rho - self.ram_radius, top - z0)
        f = np.minimum(np.minimum(f_body, f_ped), np.minimum(f_cap, f_ram))
        if not want_part:
            return f, None, None
        part = np.argmin(np.stack([f_body, f_ped, f_cap, f_ram]), axis=0)
        return f, part, p0

    def soil_volume(self) -> float:
        """True soil volume (mm³): inside the membrane's inner surface, between the end faces."""
        return integrate_volume(self.soil_radius, 0.0, self.Hb)
