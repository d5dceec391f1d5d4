"""Named benchmark scenarios: a simulated world, its target layout, the lab's nominal rig file
and the test procedure to run before photographing.

Each ``Scenario`` holds two kinds of configuration, kept apart on purpose:

- the world's truth (``world``: a ``WorldConfig``; the specimen's true eccentricity and tilt,
  the cell's true offset, tilt, imperfection and pressure response), which only the simulation
  reads;
- what a lab would write down and hand to the product: the target layout (``layout``: the
  design of what is stuck where, written as a ``targets.*.toml``) and the nominal rig geometry
  (``rig``: catalogue/caliper sizes of the cell and specimen, the cell axis *nominally* at the
  origin; handbook refractive indices; written as a ``rig.geometry.*.toml``). It is not the
  world's truth: the world's cell walls are a few 0.01 mm off the catalogue's (see LAB_N_*).
  ``write_product_files`` writes those two files (and the camera file) into a rendered set's
  folder; the product reads nothing else. Rendering and the check that a cached set's photos
  are the scenario's: scenario_sets.py.

Scenarios (``SCENARIOS``):

- ``steel_<style>_<kPa>`` — the paper's stainless-steel cylinder (§5.3.1) in its 4" cell, at
  cell pressure 0, 200, 400, 600 kPa, targets printed straight on the steel (no membrane), in a
  ChArUco sheet or as 16 circles × 21 ArUco markers (the paper's 336 targets). The cylinder is
  50.8 mm (2") in diameter and 109.55 mm long, so that its volume is the paper's true volume
  222.039 cm³ (a 2" × 4" cylinder would be 205.9 cm³). The cell stickers are 2 circles × 39 plus
  8 strips of 17 (214; the layout format has equal strips, so the paper's 218 is not possible).
- ``eccentric_<style>`` — the sheared sand (6 mm at 1 mm/min under 100 kPa, valve shut) with its
  axis 4 mm off the cell's axis and tilted 1°, in the 6.5" cell tilted 0.5° and offset 1 mm.
- ``unseen_aruco4x4`` — a DICT_4X4_1000 ArUco membrane of 13 rings × 18 columns of 5.5 mm
  markers, 12/20-marker end rings of other sizes, other cell stickers and posts, 18 stations × 3
  camera heights. ``unseen_charuco6x6`` — a DICT_6X6_1000 ChArUco sheet of 22 × 12 squares of
  10.22 mm with 7.6 mm markers, 30 stations × 2 heights. Both on the sheared sand.
- ``water_index_charuco`` — the sheared sand with the cell's water at n = 1.3331 while the rig
  file says 1.333 (≈ 1 °C); ``water_index_charuco_ref`` is the same world with 1.333.

Lengths mm, angles degrees, pressures kPa.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace
from pathlib import Path

from photosoil_lab.config import toml_value
from recon.rig import CellNominal, RigGeometry, SpecimenNominal
from recon.targets import (ArucoGrid, CellStickers, CharucoSheet, ControlPost, MarkerRing,
                           TargetLayout)
from tests.fakes.world import SHEARED_SAND, Procedure
from tests.fakes.world_config import (CellConfig, RigConfig, SpecimenConfig, WorldConfig)

N_AIR, N_ACRYLIC, N_WATER = 1.000277, 1.491, 1.333     # the simulated world's (truth)

# What a lab types into its rig file (``rig``) is not the world's truth but handbook and catalogue
# values, to the digits they are quoted with:
# - air 1.0003 (1.00027-1.00029 at 15-30 °C, sea level); PMMA 1.49 (datasheets: 1.49; the world's
#   tubes are 1.491); water 1.333 (20 °C, sodium D line: the world's water is the same 1.333, so a
#   water index off by its temperature or wavelength, ~±0.001, is not tested here);
# - the cell's wall from the maker's catalogue, while the world's tube is within its tolerance, a
#   few 0.01 mm off (``*_WALL_MM`` below), which the product cannot know (it refines the outer
#   surface from the stickers but keeps the rig file's wall);
# - the tube's end heights measured with a rule to the nearest mm (the product uses them only to
#   tell where a ray can cross the wall);
# - the specimen's caliper size and the membrane's micrometer thickness: here still the world's
#   own values (not judged as a tolerance either).
LAB_N_AIR, LAB_N_ACRYLIC, LAB_N_WATER = 1.0003, 1.49, 1.333


@dataclass(frozen=True)
class Scenario:
    name: str
    summary: str
    world: WorldConfig            # truth: the simulation only
    layout: TargetLayout          # the lab's target layout (written for the product)
    rig: RigGeometry              # the lab's nominal rig geometry (written for the product)
    procedure: Procedure
    scale: float = 0.5            # default image scale (fraction of 4928 × 3264)
    unseen: bool = False          # a layout the shipped configs do not describe

    @property
    def style(self) -> str:
        return self.layout.membrane_style


# ---- the paper's steel cylinder in its 4" cell ------------------------------------------------
INCH = 25.4
STEEL_VOLUME_MM3 = 222_039.0                 # paper §5.4.1, "true" value measured in air
STEEL_DIAMETER = 2 * INCH
STEEL_HEIGHT = round(STEEL_VOLUME_MM3 / (math.pi * (STEEL_DIAMETER / 2) ** 2), 2)   # 109.55
STEEL_CELL_MID_Z = 56.0
STEEL_CELL_LENGTH = 8 * INCH
STEEL_CELL_WALL_CATALOGUE_MM = round(0.24 * INCH, 4)   # 6.096: the 4" cell's catalogue wall
STEEL_CELL_WALL_MM = 6.12                              # the world's tube: +0.024 mm (0.4 %)
# true tube ends −45.6 and 157.6 mm: what the lab measures with a rule
STEEL_CELL_Z_RANGE_LAB = (-46.0, 158.0)


def steel_world() -> WorldConfig:
    return WorldConfig(
        soil="rigid",
        specimen=SpecimenConfig(
            diameter_mm=STEEL_DIAMETER, height_mm=STEEL_HEIGHT, membrane_mm=0.0,
            eccentricity_mm=(0.6, -0.4), tilt_deg=(0.2, -0.12),   # as set on the pedestal
            e2=0.0, e3=0.0, prep_bulge_mm=0.0,                    # machined: a true cylinder
            pedestal_height_mm=60.0, cap_height_mm=20.0, ram_radius_mm=10.0),
        cell=CellConfig(
            outer_radius_mm=2 * INCH, wall_mm=STEEL_CELL_WALL_MM, height_mm=STEEL_CELL_LENGTH,
            mid_z_mm=STEEL_CELL_MID_Z, offset_mm=(-0.5, 0.35), tilt_deg=(0.25, -0.3),
            A0=-0.0007, B0=0.0076,                 # paper Table 4 at 0 kPa: not a true cylinder
            expansion_mm_per_kPa=0.3 / 600.0,      # ~0.3 mm at 600 kPa (paper Fig. 14)
            n_acrylic=N_ACRYLIC, n_water=N_WATER, n_air=N_AIR),
        # 0.8 × the default rig: the 109.55 mm cylinder fills the frame as the 137 mm sand does
        rig=RigConfig(radius_mm=560.0, camera_heights_mm=(20.0, 90.0), aim_z_mm=55.0,
                      stations=24, azimuth0_deg=3.0, seed=11))


def steel_layout(style: str) -> TargetLayout:
    circumference = 2 * math.pi * (STEEL_DIAMETER / 2)        # printed straight on the steel
    sheet = CharucoSheet(squares_x=20, squares_y=13, square_mm=round(circumference / 20, 6),
                         marker_mm=5.6, first_id=0)
    sheet = replace(sheet, z_bottom_mm=round((STEEL_HEIGHT - sheet.height_mm) / 2, 4))
    grid = ArucoGrid(rings=16, columns=21, marker_mm=4.5, first_id=0,     # the paper's 336
                     z_first_mm=5.0, z_last_mm=STEEL_HEIGHT - 5.0)
    membrane = {"membrane_charuco": sheet} if style == "charuco" else {"membrane_aruco": grid}
    return TargetLayout(
        dictionary="DICT_5X5_1000", membrane_style=style, **membrane,
        pedestal=MarkerRing(count=16, marker_mm=5.0, first_id=400, offset_mm=9.0),
        cap=MarkerRing(count=16, marker_mm=5.0, first_id=420, offset_mm=9.0),
        cell=CellStickers(first_id=500, marker_mm=5.5, ring_z_mm=(-18.0, 128.0), per_ring=39,
                          strips=8, strip_z_mm=(-28.0, 138.0), per_strip=19, theta0_deg=4.0),
        control=(ControlPost(centre_mm=(0.0, 105.0), width_mm=25.0, marker_mm=15.0,
                             z_mm=(-30.0, -6.0, 18.0, 42.0, 66.0, 90.0, 114.0, 138.0), first_id=800),
                 ControlPost(centre_mm=(0.0, -105.0), width_mm=25.0, marker_mm=15.0,
                             z_mm=(-30.0, -6.0, 18.0, 42.0, 66.0, 90.0, 114.0, 138.0), first_id=840)))


def steel_rig() -> RigGeometry:
    """What the lab knows (see LAB_N_*): the 4" cell's catalogue OD and wall, its ends measured
    to the mm, handbook indices, and the cylinder's caliper size. No offsets, tilts or pressure
    expansion, and not the tube's true wall."""
    return RigGeometry(
        cell=CellNominal(outer_radius_mm=2 * INCH, wall_mm=STEEL_CELL_WALL_CATALOGUE_MM,
                         axis_xy_mm=(0.0, 0.0), z_range_mm=STEEL_CELL_Z_RANGE_LAB,
                         n_air=LAB_N_AIR, n_acrylic=LAB_N_ACRYLIC, n_water=LAB_N_WATER),
        specimen=SpecimenNominal(diameter_mm=STEEL_DIAMETER, height_mm=STEEL_HEIGHT, membrane_mm=0.0))


# ---- the shipped 6.5" cell (the default world) -------------------------------------------------
SAND_CELL_WALL_CATALOGUE_MM = round(0.38 * INCH, 4)    # 9.652: the 6.5" cell's catalogue wall
# the scenarios' tube: −0.032 mm (0.3 %); the default world's 9.65 is the catalogue value to 2 µm
SAND_CELL_WALL_MM = 9.62


def default_rig() -> RigGeometry:
    """What the lab knows of the 6.5" cell (see LAB_N_*): catalogue OD and wall, its ends to
    the nearest 5 mm (true −80.4 and 224.4 mm), handbook indices; the specimen's nominal size.
    (config/rig.geometry.sim.toml, for the default world, still has the world's 1.491 and 9.65.)"""
    return RigGeometry(cell=CellNominal(outer_radius_mm=82.55, wall_mm=SAND_CELL_WALL_CATALOGUE_MM,
                                        axis_xy_mm=(0.0, 0.0), z_range_mm=(-80.0, 225.0),
                                        n_air=LAB_N_AIR, n_acrylic=LAB_N_ACRYLIC, n_water=LAB_N_WATER),
                       specimen=SpecimenNominal(diameter_mm=71.0, height_mm=137.0, membrane_mm=0.3))


ECC_CELL_OFFSET = (0.8, 0.6)              # 1.0 mm
ECC_RELATIVE = (2.83, -2.83)              # specimen axis vs cell axis at the pedestal face: 4.0 mm


def eccentric_world() -> WorldConfig:
    base = WorldConfig()
    cell = replace(base.cell, offset_mm=ECC_CELL_OFFSET, tilt_deg=(0.35, -0.35),    # 0.49°
                   wall_mm=SAND_CELL_WALL_MM)
    # the cell axis at global z = 0 (its origin sits at mid_z on a tilted axis)
    from tests.fakes.world import rotation_xy
    axis = rotation_xy(cell.tilt_deg)[:, 2]
    at0 = [cell.offset_mm[i] - axis[i] / axis[2] * cell.mid_z_mm for i in range(2)]
    ecc = (round(at0[0] + ECC_RELATIVE[0], 4), round(at0[1] + ECC_RELATIVE[1], 4))
    spec = replace(base.specimen, eccentricity_mm=ecc, tilt_deg=(0.7, 0.7))           # 0.99°
    return replace(base, specimen=spec, cell=cell, rig=replace(base.rig, seed=13))


def shipped_layout(style: str) -> TargetLayout:
    return TargetLayout(membrane_style=style)


# ---- layouts the shipped configs do not know --------------------------------------------------
def unseen_aruco_layout() -> TargetLayout:
    return TargetLayout(
        dictionary="DICT_4X4_1000", membrane_style="aruco",
        membrane_aruco=ArucoGrid(rings=13, columns=18, marker_mm=5.5, first_id=40,
                                 z_first_mm=6.0, z_last_mm=131.0, theta0_deg=6.0),
        pedestal=MarkerRing(count=12, marker_mm=7.0, first_id=500, offset_mm=14.0, theta0_deg=7.5),
        cap=MarkerRing(count=20, marker_mm=5.0, first_id=540, offset_mm=10.0, theta0_deg=-4.0),
        cell=CellStickers(first_id=700, marker_mm=6.5, ring_z_mm=(-26.0, 164.0), per_ring=44,
                          strips=5, strip_z_mm=(-34.0, 172.0), per_strip=14, theta0_deg=2.0),
        control=(ControlPost(centre_mm=(12.0, 142.0), width_mm=32.0, rotation_deg=10.0,
                             marker_mm=18.0, z_mm=(-45.0, -12.0, 21.0, 54.0, 87.0, 120.0, 153.0),
                             first_id=900),
                 ControlPost(centre_mm=(-12.0, -142.0), width_mm=32.0, rotation_deg=10.0,
                             marker_mm=18.0, z_mm=(-45.0, -12.0, 21.0, 54.0, 87.0, 120.0, 153.0),
                             first_id=930)))


def unseen_charuco_layout() -> TargetLayout:
    circumference = 2 * math.pi * (35.5 + 0.3)
    sheet = CharucoSheet(squares_x=22, squares_y=12, square_mm=round(circumference / 22, 6),
                         marker_mm=7.6, first_id=20, seam_deg=37.0)
    sheet = replace(sheet, z_bottom_mm=round((137.0 - sheet.height_mm) / 2, 4))
    return TargetLayout(
        dictionary="DICT_6X6_1000", membrane_style="charuco", membrane_charuco=sheet,
        pedestal=MarkerRing(count=20, marker_mm=5.5, first_id=300, offset_mm=10.0, theta0_deg=3.0),
        cap=MarkerRing(count=14, marker_mm=6.5, first_id=330, offset_mm=13.0, theta0_deg=11.0),
        cell=CellStickers(first_id=400, marker_mm=7.5, ring_z_mm=(-24.0, 166.0), per_ring=52,
                          strips=7, strip_z_mm=(-33.0, 175.0), per_strip=18, theta0_deg=11.0),
        control=(ControlPost(centre_mm=(-8.0, 138.0), width_mm=28.0, rotation_deg=-8.0,
                             marker_mm=19.0, z_mm=(-42.0, -14.0, 14.0, 42.0, 70.0, 98.0, 126.0,
                                                   154.0, 182.0), first_id=700),
                 ControlPost(centre_mm=(8.0, -138.0), width_mm=28.0, rotation_deg=-8.0,
                             marker_mm=19.0, z_mm=(-42.0, -14.0, 14.0, 42.0, 70.0, 98.0, 126.0,
                                                   154.0, 182.0), first_id=750)))


def unseen_world(stations: int, heights: tuple[float, ...], seed: int) -> WorldConfig:
    base = WorldConfig()
    return replace(base, cell=replace(base.cell, wall_mm=SAND_CELL_WALL_MM),
                   rig=replace(base.rig, stations=stations, camera_heights_mm=heights,
                               azimuth0_deg=7.0, seed=seed))


def _build() -> dict[str, Scenario]:
    out: dict[str, Scenario] = {}
    for style in ("charuco", "aruco"):
        for kPa in (0, 200, 400, 600):
            name = f"steel_{style}_{kPa}"
            out[name] = Scenario(
                name, f"steel cylinder Ø50.8 × 109.55 mm in the 4\" cell at {kPa} kPa",
                steel_world(), steel_layout(style), steel_rig(),
                Procedure(cell_kPa=float(kPa), settle_s=120.0))
    for style in ("charuco", "aruco"):
        out[f"eccentric_{style}"] = Scenario(
            f"eccentric_{style}", "sheared sand 4 mm off the cell axis, tilted 1°; cell tilted 0.5°",
            eccentric_world(), shipped_layout(style), default_rig(), SHEARED_SAND)
    # the water's index off the rig file's by 0.0001 (≈ 1 °C, the rig file's stated σ): the
    # largest sensitivity (≈ −0.1 % of volume per 0.001) against a real error; the _ref twin has
    # the lab's 1.333 (everything else identical), so the pair measures the shift itself
    for name, n_w in (("water_index_charuco", LAB_N_WATER + 0.0001),
                      ("water_index_charuco_ref", LAB_N_WATER)):
        base = WorldConfig()
        world = replace(base, cell=replace(base.cell, wall_mm=SAND_CELL_WALL_MM, n_water=n_w),
                        rig=replace(base.rig, seed=31))
        out[name] = Scenario(
            name, f"sheared sand, water index {n_w:.4f} (rig file: {LAB_N_WATER})", world,
            shipped_layout("charuco"), default_rig(), SHEARED_SAND)
    out["unseen_aruco4x4"] = Scenario(
        "unseen_aruco4x4", "sheared sand, DICT_4X4_1000 ArUco 13×18, 18 stations × 3 heights",
        unseen_world(18, (12.0, 68.5, 125.0), seed=21), unseen_aruco_layout(), default_rig(),
        SHEARED_SAND, scale=0.25, unseen=True)
    out["unseen_charuco6x6"] = Scenario(
        "unseen_charuco6x6", "sheared sand, DICT_6X6_1000 ChArUco 22×12, 30 stations × 2 heights",
        unseen_world(30, (30.0, 107.0), seed=23), unseen_charuco_layout(), default_rig(),
        SHEARED_SAND, scale=0.25, unseen=True)
    return out


SCENARIOS: dict[str, Scenario] = _build()


# ---- the files the product reads ------------------------------------------------------------
def to_toml(obj, skip: tuple[str, ...] = ()) -> str:
    """A frozen config dataclass as TOML that ``photosoil_lab.config.load_config`` reads back
    to an equal object (nested dataclasses as tables, tuples of them as arrays of tables; None
    fields left out, i.e. at their default)."""
    lines: list[str] = []
    tables: list[tuple[str, object]] = []
    arrays: list[tuple[str, tuple]] = []
    for f in dataclasses.fields(obj):
        if f.name in skip:
            continue
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            tables.append((f.name, v))
        elif isinstance(v, tuple) and v and all(dataclasses.is_dataclass(x) for x in v):
            arrays.append((f.name, v))
        else:
            lines.append(f"{f.name} = {toml_value(v)}")
    for name, v in tables:
        lines += ["", f"[{name}]", to_toml(v).rstrip("\n")]
    for name, items in arrays:
        for x in items:
            lines += ["", f"[[{name}]]", to_toml(x).rstrip("\n")]
    return "\n".join(lines).lstrip("\n") + "\n"


def layout_toml(layout: TargetLayout, header: str = "") -> str:
    inactive = "membrane_charuco" if layout.membrane_style == "aruco" else "membrane_aruco"
    return header + to_toml(layout, skip=(inactive,))


def write_product_files(scenario: Scenario, set_dir: Path, camera=None) -> dict[str, Path]:
    """Write the scenario's ``targets.toml`` and ``rig.geometry.toml`` (and, given the camera
    model, ``camera.toml``) into ``set_dir``: everything ``photosoil reconstruct`` needs."""
    set_dir = Path(set_dir)
    set_dir.mkdir(parents=True, exist_ok=True)
    head = (f"# Scenario {scenario.name}: {scenario.summary}\n"
            "# Written by tests/benchmarks/scenarios.py: what the lab stuck on the rig (target layout)\n\n")
    paths = {"targets": set_dir / "targets.toml", "rig": set_dir / "rig.geometry.toml"}
    paths["targets"].write_text(layout_toml(scenario.layout, head), encoding="utf-8")
    paths["rig"].write_text(
        f"# Scenario {scenario.name}: NOMINAL rig geometry (catalogue and caliper sizes, the cell\n"
        "# axis nominally at the origin) - never the simulation's true offsets, tilts or expansion.\n\n"
        + to_toml(scenario.rig), encoding="utf-8")
    if camera is not None:
        from photosoil_lab.cmd_calibrate import write_camera_file
        paths["camera"] = write_camera_file(
            set_dir / "camera.toml", camera,
            {"method": "simulated camera's own model (calibration is benchmarked apart)"})
    return paths


def world_of(scenario: Scenario):
    """A fresh world for the scenario, after its procedure (for tests and checks)."""
    from tests.fakes.clock import SimClock
    from tests.fakes.world import World
    clock = SimClock(speed=None)
    world = World(config=scenario.world, layout=scenario.layout, clock=clock)
    scenario.procedure.run(world, clock)
    return world


__all__ = ["Procedure", "SHEARED_SAND", "Scenario", "SCENARIOS", "to_toml", "layout_toml",
           "write_product_files", "world_of"]
