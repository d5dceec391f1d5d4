"""Nominal geometry of the rig that the reconstruction needs (from the rig file's [cell] and
[specimen] tables). Nominal means as built or as measured by the lab — not the truth of the
simulation. Lengths mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class CellNominal:
    outer_radius_mm: float = 82.55
    wall_mm: float = 9.65
    axis_xy_mm: tuple[float, float] = (0.0, 0.0)    # where the cell axis roughly is
    z_range_mm: tuple[float, float] = (-80.0, 225.0)  # global heights of the tube's ends
    n_air: float = 1.000277
    n_acrylic: float = 1.491
    n_water: float = 1.333

    def __post_init__(self) -> None:
        if not 0 < self.wall_mm < self.outer_radius_mm:
            raise ValueError(f"wall_mm = {self.wall_mm}: expected between 0 and outer_radius_mm")
        for name in ("n_air", "n_acrylic", "n_water"):
            if not 1.0 <= getattr(self, name) < 3.0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected a refractive index in [1, 3)")


@dataclass(frozen=True)
class SpecimenNominal:
    diameter_mm: float = 71.0       # initial soil diameter
    height_mm: float = 137.0        # initial soil height
    membrane_mm: float = 0.3        # unstretched membrane thickness
    # outer diameter where the pedestal and cap ring markers sit (default: the specimen's
    # diameter plus two membrane thicknesses, i.e. markers on the membrane over the platens)
    pedestal_diameter_mm: float | None = None

    @property
    def ring_radius_mm(self) -> float:
        """Nominal radius of the pedestal and cap ring markers' surface (mm)."""
        if self.pedestal_diameter_mm:
            return self.pedestal_diameter_mm / 2
        return self.diameter_mm / 2 + self.membrane_mm


@dataclass(frozen=True)
class RigGeometry:
    cell: CellNominal = field(default_factory=CellNominal)
    specimen: SpecimenNominal = field(default_factory=SpecimenNominal)
