"""Typed configuration of the simulated world (defaults = the embedded demo world).

Everything here is *truth*: the product never reads it. A TOML file with the same tables
(see ``config/world.sim.toml``) overrides any part; unknown keys are errors.
Lengths mm, angles degrees, pressures kPa, times s unless a name says otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class SpecimenConfig:
    diameter_mm: float = 71.0
    height_mm: float = 137.0
    membrane_mm: float = 0.3
    eccentricity_mm: tuple[float, float] = (0.8, -0.5)   # axis offset from the global z axis
    tilt_deg: tuple[float, float] = (0.25, -0.15)        # rotation about global x, then y
    e2: float = 0.08          # non-axisymmetry of the bulge (fractions of the bulge)
    phi2_deg: float = 30.0
    e3: float = 0.04
    phi3_deg: float = 110.0
    prep_bulge_mm: float = 0.05
    band_dip_deg: float = 52.0       # inclination of the shear-band plane from horizontal
    band_azimuth_deg: float = 40.0   # direction (specimen frame) in which the plane dips
    band_z_mm: float = 62.0          # height where the plane crosses the axis
    band_width_mm: float = 2.0       # half-width of the band (the slip goes from 0 to full)
    pedestal_height_mm: float = 90.0   # reaches down into the cell base
    cap_height_mm: float = 25.0
    ram_radius_mm: float = 12.5

    def __post_init__(self) -> None:
        if self.diameter_mm <= 0 or self.height_mm <= 0 or self.membrane_mm < 0:
            raise ValueError("specimen diameter_mm, height_mm must be > 0 and membrane_mm ≥ 0")


@dataclass(frozen=True)
class CellConfig:
    outer_radius_mm: float = 82.55      # 6.5" OD
    wall_mm: float = 9.65               # 0.38"
    height_mm: float = 304.8            # 12"
    mid_z_mm: float = 72.0              # global height of the tube's mid-height
    offset_mm: tuple[float, float] = (0.6, -0.4)
    tilt_deg: tuple[float, float] = (-0.3, 0.2)
    A0: float = -0.00008                # imperfection of the unpressurised tube (mm²/mm²)
    B0: float = 0.004                   # (mm²/mm)
    expansion_mm_per_kPa: float = 0.3 / 600.0   # outer radius at mid-height (paper Table 4)
    creep_fraction: float = 0.15        # creep expansion at long times / elastic expansion
    creep_tau_s: float = 4 * 3600.0
    poisson: float = 0.37
    n_acrylic: float = 1.491
    n_water: float = 1.333
    n_air: float = 1.000277


@dataclass(frozen=True)
class CameraConfig:
    """The true intrinsics at full resolution (a Nikon D7000 with a 50 mm lens)."""

    width: int = 4928
    height: int = 3264
    fx: float = 10962.5     # 53.39 mm / 4.87 µm
    fy: float = 10962.5
    cx: float = 2475.3
    cy: float = 1623.8
    k1: float = -0.095
    k2: float = 0.14
    p1: float = 2.0e-4
    p2: float = -1.5e-4
    k3: float = 0.0


@dataclass(frozen=True)
class RigConfig:
    """A rotary stage carrying one or more cameras on one arm round the cell axis."""

    radius_mm: float = 700.0
    camera_heights_mm: tuple[float, ...] = (25.0, 112.0)
    aim_z_mm: float = 68.5
    stations: int = 24
    azimuth0_deg: float = 3.0
    wobble_mm: float = 2.0
    wobble_deg: float = 0.3
    seed: int = 7


@dataclass(frozen=True)
class RenderConfig:
    blur_px: float = 0.5        # Gaussian sigma of the optics, in output pixels
    noise_dn: float = 1.5       # sensor noise sigma, 8-bit counts
    supersample: int = 3        # n × n samples on pixels at geometric edges
    jpeg_quality: int = 95
    workers: int = 2


@dataclass(frozen=True)
class PressureConfig:
    ramp_kPa_per_s: float = 5.0
    stage_deg_per_s: float = 30.0


@dataclass(frozen=True)
class WorldConfig:
    soil: Literal["sand", "unsaturated", "rigid"] = "sand"
    specimen: SpecimenConfig = field(default_factory=SpecimenConfig)
    cell: CellConfig = field(default_factory=CellConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    devices: PressureConfig = field(default_factory=PressureConfig)
