"""Nominal geometry of the rig that the reconstruction needs (from the rig file's [cell] and
[specimen] tables). Nominal means as built or as measured by the lab — not the truth of the
simulation. Lengths mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class CellNominal:
    # defaults: config/rig.geometry.sim.toml's catalogue and handbook values for the 6.5″ cell
    outer_radius_mm: float = 82.55
    wall_mm: float = 9.652
    axis_xy_mm: tuple[float, float] = (0.0, 0.0)    # where the cell axis roughly is
    z_range_mm: tuple[float, float] = (-80.0, 225.0)  # global heights of the tube's ends
    n_air: float = 1.0003
    n_acrylic: float = 1.49
    n_water: float = 1.333
    # standard uncertainties of the four above, propagated into the volume's σ: the wall as
    # measured at the tube's ends (a catalogue wall unmeasured is ± 5–10 %: say so here), a
    # handbook n_acrylic (cast PMMA grades 1.489–1.492 at 589 nm), n_water with the cell
    # water's temperature known to ±1 °C (−0.0001 per °C) at the camera's light, n_air over the
    # lab's temperature and pressure (1.00027–1.00030)
    wall_sigma_mm: float = 0.03
    n_acrylic_sigma: float = 0.001
    n_water_sigma: float = 0.0001
    n_air_sigma: float = 0.00002

    def __post_init__(self) -> None:
        if not 0 < self.wall_mm < self.outer_radius_mm:
            raise ValueError(f"wall_mm = {self.wall_mm}: expected between 0 and outer_radius_mm")
        for name in ("n_air", "n_acrylic", "n_water"):
            if not 1.0 <= getattr(self, name) < 3.0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected a refractive index in [1, 3)")
        for name in ("wall_sigma_mm", "n_acrylic_sigma", "n_water_sigma", "n_air_sigma"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected a standard uncertainty "
                                 "≥ 0 (and < 1)")

    def parameter_sigma(self) -> dict[str, float]:
        """Standard uncertainty of each refraction-model parameter (recon.rig_sensitivity)."""
        return {"wall_mm": self.wall_sigma_mm, "n_acrylic": self.n_acrylic_sigma,
                "n_water": self.n_water_sigma, "n_air": self.n_air_sigma}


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
