"""The acrylic cell's true geometry and its pressure response; the world's own optics.

Cell local frame: z' along the cell axis, origin at the cell's nominal mid-height on the axis;
global = origin + R @ local. Each wall is the paper's quadric (Eq. 7, with the axis named z'):
``x'^2 + y'^2 = A z'^2 + B z' + C``. Pressure expands the wall into a barrel (0 at the end
plates, most at mid-height); the inner wall expands more than the outer (Lamé thick tube), so
the wall thins a little under pressure. Creep is a first-order lag on a fraction of the
elastic expansion. Lengths mm, pressures kPa, times s.

The optics here (ray–quadric intersection, vector Snell) belong to the simulated world; the
product's reconstruction has its own, and the renderer is checked against a third, independent
projection (Fermat's principle) in the tests.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tests.fakes.frames import rows_times


@dataclass(frozen=True)
class Quadric:
    A: float
    B: float
    C: float

    def radius(self, z):
        return np.sqrt(self.A * z * z + self.B * z + self.C)


def lame_ratio(r_in: float, r_out: float, poisson: float) -> float:
    """u(r_in)/u(r_out) for a thick tube under internal pressure (plane stress)."""
    b2 = r_out * r_out
    u = lambda r: (1 - poisson) * r + (1 + poisson) * b2 / r  # noqa: E731 (common factor dropped)
    return u(r_in) / u(r_out)


@dataclass(frozen=True)
class CellGeometry:
    origin: np.ndarray
    R: np.ndarray
    outer: Quadric
    inner: Quadric
    z_min: float          # local axial extent of the tube
    z_max: float
    n_air: float
    n_acrylic: float
    n_water: float

    @staticmethod
    def build(origin, R, outer_radius, wall, half_height, expansion_outer_mm, lame, A0, B0,
              n_air, n_acrylic, n_water) -> "CellGeometry":
        """Walls whose radius grows by ``expansion·(1 − (z'/h)²)`` on the imperfect tube
        r² = (R + …)² + A0 z'² + B0 z'. Written exactly as quadrics in z'."""
        def quad(r, du):
            # (r + du (1 - z²/h²))² ≈ r² + 2 r du − 2 r du z²/h² (du² terms < 1e-4 mm², dropped
            # from the model itself: the truth IS this quadric)
            return Quadric(A=A0 - 2 * r * du / half_height ** 2, B=B0, C=r * r + 2 * r * du)
        return CellGeometry(origin=np.asarray(origin, float), R=np.asarray(R, float),
                            outer=quad(outer_radius, expansion_outer_mm),
                            inner=quad(outer_radius - wall, expansion_outer_mm * lame),
                            z_min=-half_height, z_max=half_height,
                            n_air=n_air, n_acrylic=n_acrylic, n_water=n_water)

    def to_local(self, x):
        return rows_times(x - self.origin, self.R)

    def dir_to_local(self, d):
        return rows_times(d, self.R)

    def to_global(self, p):
        return rows_times(p, self.R.T) + self.origin

    def truth(self) -> dict:
        return {"origin": self.origin.tolist(), "R": self.R.tolist(),
                "outer": vars(self.outer).copy(), "inner": vars(self.inner).copy(),
                "z_min_mm": self.z_min, "z_max_mm": self.z_max,
                "n_air": self.n_air, "n_acrylic": self.n_acrylic, "n_water": self.n_water}


def intersect_quadric(q: Quadric, o, d, far: bool):
    """Ray o + t d (local frame, (N,3)) against the quadric; the near or far root, NaN if none."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2 - q.A * d[:, 2] ** 2
    b = 2 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]) - 2 * q.A * o[:, 2] * d[:, 2] - q.B * d[:, 2]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - q.A * o[:, 2] ** 2 - q.B * o[:, 2] - q.C
    disc = b * b - 4 * a * c
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    # numerically stable roots
    qq = -0.5 * (b + np.copysign(sq, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = qq / a
        t2 = c / qq
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    t = hi if far else np.where(lo > 1e-9, lo, hi)
    return np.where(ok & (t > 1e-9), t, np.nan)


def quadric_normal(q: Quadric, p):
    """Unit outward normal of the quadric at local points p (pointing away from the axis)."""
    n = np.stack([2 * p[:, 0], 2 * p[:, 1], -(2 * q.A * p[:, 2] + q.B)], axis=-1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def refract(i, n, eta):
    """Vector Snell: unit incident i, unit normal n (any side), eta = n1/n2.

    Returns (refracted unit direction, total-internal-reflection mask)."""
    cos_i = np.einsum("ij,ij->i", i, n)
    n = np.where((cos_i > 0)[:, None], -n, n)   # make i·n < 0
    cos_i = -np.abs(cos_i)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    tir = k < 0
    r = eta * i - (eta * cos_i + np.sqrt(np.where(tir, 0.0, k)))[:, None] * n
    return r, tir
