"""The one shared simulation state of the triaxial rig, advanced by one clock.

Every simulated device reads and writes this object: the load frame moves the platen, the
controllers set pressures and read volumes, the valve opens and shuts drainage, the rotary
stage turns, and the camera renders what is there now. Every getter first integrates the
state up to ``clock.now()``, so a clock running faster than real time ages the whole rig.
The geometry at any instant (``specimen_geometry()``, ``cell_geometry()``) follows from the
state: the specimen's shape from the soil model's strains, the cell's from its pressure.
"""
from __future__ import annotations

import threading
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.camera import CameraModel, Pose
from recon.targets import TargetLayout
from tests.fakes.cell import CellGeometry, lame_ratio
from tests.fakes.clock import SimClock
from tests.fakes.specimen import SpecimenGeometry
from tests.fakes.world_config import WorldConfig

CHANNELS = ("cell", "back", "air")
MAX_STEP_S = 10.0


def rotation_xy(tilt_deg) -> np.ndarray:
    """Rotation about global x by tilt[0], then about y by tilt[1] (degrees)."""
    ax, ay = np.deg2rad(tilt_deg[0]), np.deg2rad(tilt_deg[1])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


def rotation_vector(v) -> np.ndarray:
    v = np.asarray(v, float)
    th = np.linalg.norm(v)
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


@dataclass(frozen=True)
class Station:
    index: int
    camera: int         # which camera on the stage arm
    azimuth_deg: float  # stage angle


def make_soil(kind: str, diameter_mm: float, height_mm: float):
    from tests.fakes import soil
    if kind == "sand":
        return soil.DrainedSand(height_mm=height_mm, diameter_mm=diameter_mm)
    if kind == "rigid":
        return soil.RigidSpecimen(height_mm=height_mm, diameter_mm=diameter_mm)
    return soil.UnsaturatedSoil(height_mm=height_mm, diameter_mm=diameter_mm)


class World:
    def __init__(self, config: WorldConfig = WorldConfig(), layout: TargetLayout = TargetLayout(),
                 clock: SimClock | None = None) -> None:
        self.config = config
        self.layout = layout
        self.clock = clock or SimClock(speed=None)
        self._lock = threading.RLock()
        sp = config.specimen
        self.soil = make_soil(config.soil, sp.diameter_mm, sp.height_mm)
        self._t = self.clock.now()
        self._platen_mm = 0.0            # total shortening applied, compression +
        self._platen_zero_mm = 0.0
        self._rate_mm_per_min = 0.0
        self._p = {c: 0.0 for c in CHANNELS}
        self._p_target = {c: 0.0 for c in CHANNELS}
        self._valve_open = True
        self._creep_mm = 0.0             # creep part of the cell's outer-wall expansion
        self._stage_deg = 0.0
        self._stage_target = 0.0
        self._volume0 = {"cell": 200_000.0, "back": 200_000.0, "air": 0.0}   # 200 cm³ controllers
        self._stations = self._make_stations()
        self._wall_lame = lame_ratio(config.cell.outer_radius_mm - config.cell.wall_mm,
                                     config.cell.outer_radius_mm, config.cell.poisson)

    # ---- time ---------------------------------------------------------------------------
    def advance(self) -> float:
        """Integrate the state up to the clock's present; returns the simulated time (s)."""
        with self._lock:
            now = self.clock.now()
            while self._t < now - 1e-12:
                dt = min(MAX_STEP_S, now - self._t)
                self._step(dt)
                self._t += dt
            return self._t

    def _step(self, dt: float) -> None:
        ramp = self.config.devices.ramp_kPa_per_s * dt
        for c in CHANNELS:
            self._p[c] += float(np.clip(self._p_target[c] - self._p[c], -ramp, ramp))
        d_axial = self._rate_mm_per_min / 60.0 * dt
        self._platen_mm += d_axial
        self.soil.advance(dt, d_axial, cell_kPa=self._p["cell"], pore_water_kPa=self._p["back"],
                          pore_air_kPa=self._p["air"], drainage_open=self._valve_open)
        cc = self.config.cell
        creep_eq = cc.creep_fraction * cc.expansion_mm_per_kPa * self._p["cell"]
        self._creep_mm += (creep_eq - self._creep_mm) * (1 - np.exp(-dt / cc.creep_tau_s))
        step = self.config.devices.stage_deg_per_s * dt
        self._stage_deg += float(np.clip(self._stage_target - self._stage_deg, -step, step))

    # ---- load frame ---------------------------------------------------------------------
    def set_platen_rate(self, mm_per_min: float) -> None:
        with self._lock:
            self.advance()
            self._rate_mm_per_min = float(mm_per_min)

    def platen_rate_mm_per_min(self) -> float:
        return self._rate_mm_per_min

    def platen_displacement_mm(self) -> float:
        with self._lock:
            self.advance()
            return self._platen_mm - self._platen_zero_mm

    def zero_platen(self) -> None:
        with self._lock:
            self.advance()
            self._platen_zero_mm = self._platen_mm

    def axial_load_kN(self) -> float:
        with self._lock:
            self.advance()
            area = self.soil.volume_mm3 / (self.soil.height0_mm * (1 - self.soil.axial_strain))
            return self.soil.deviator_kPa * area * 1e-6

    # ---- pressure / volume controllers -------------------------------------------------
    def _check(self, channel: str) -> None:
        if channel not in CHANNELS:
            raise ValueError(f"unknown controller channel {channel!r}: expected one of {CHANNELS}")

    def set_pressure_target(self, channel: str, kPa: float) -> None:
        self._check(channel)
        with self._lock:
            self.advance()
            self._p_target[channel] = float(kPa)

    def pressure_target_kPa(self, channel: str) -> float:
        self._check(channel)
        return self._p_target[channel]

    def pressure_kPa(self, channel: str) -> float:
        self._check(channel)
        with self._lock:
            self.advance()
            return self._p[channel]

    def controller_volume_mm3(self, channel: str) -> float:
        """Volume held in a controller (mm³). Water into the specimen leaves the back controller
        (the burette); the cell controller makes up the cell's expansion, less the specimen's
        volume change and the ram's intrusion."""
        self._check(channel)
        with self._lock:
            self.advance()
            if channel == "back":
                return self._volume0["back"] - self.soil.water_volume_change_mm3
            if channel == "cell":
                cc = self.config.cell
                r_in = cc.outer_radius_mm - cc.wall_mm
                du_in = self._outer_expansion_mm() * self._wall_lame
                cavity = 2 * np.pi * r_in * du_in * (4.0 / 3.0) * (cc.height_mm / 2)
                ram = np.pi * self.config.specimen.ram_radius_mm ** 2 * self._platen_mm
                specimen = self.soil.volume_mm3 - self.soil.volume0_mm3
                return self._volume0["cell"] - (cavity - specimen - ram)
            return self._volume0["air"]

    # ---- drainage valve -----------------------------------------------------------------
    def set_valve_open(self, is_open: bool) -> None:
        with self._lock:
            self.advance()
            self._valve_open = bool(is_open)

    def valve_open(self) -> bool:
        return self._valve_open

    # ---- rotary stage -------------------------------------------------------------------
    def set_stage_target_deg(self, angle_deg: float) -> None:
        with self._lock:
            self.advance()
            self._stage_target = float(angle_deg)

    def stage_target_deg(self) -> float:
        return self._stage_target

    def stage_angle_deg(self) -> float:
        with self._lock:
            self.advance()
            return self._stage_deg

    def stage_in_position(self) -> bool:
        return abs(self.stage_angle_deg() - self._stage_target) < 1e-3

    # ---- geometry now -------------------------------------------------------------------
    def _outer_expansion_mm(self) -> float:
        return self.config.cell.expansion_mm_per_kPa * self._p["cell"] + self._creep_mm

    def cell_geometry(self) -> CellGeometry:
        cc = self.config.cell
        with self._lock:
            self.advance()
            origin = np.array([cc.offset_mm[0], cc.offset_mm[1], cc.mid_z_mm])
            return CellGeometry.build(origin, rotation_xy(cc.tilt_deg), cc.outer_radius_mm, cc.wall_mm,
                                      cc.height_mm / 2, self._outer_expansion_mm(), self._wall_lame,
                                      cc.A0, cc.B0, cc.n_air, cc.n_acrylic, cc.n_water)

    def specimen_geometry(self) -> SpecimenGeometry:
        with self._lock:
            self.advance()
            return build_specimen(self.config, self.soil.axial_strain, self.soil.volume_mm3,
                                  self.soil.post_peak_slip_mm)

    # ---- cameras ------------------------------------------------------------------------
    def camera_model(self) -> CameraModel:
        c = self.config.camera
        return CameraModel(**vars(c))

    def _make_stations(self) -> list[Station]:
        rig = self.config.rig
        out = []
        for cam in range(len(rig.camera_heights_mm)):
            for k in range(rig.stations):
                out.append(Station(len(out), cam, rig.azimuth0_deg + 360.0 * k / rig.stations))
        return out

    @property
    def stations(self) -> list[Station]:
        return list(self._stations)

    def camera_pose(self, camera: int, azimuth_deg: float) -> Pose:
        """True pose of a camera on the stage arm at a stage angle, with its seeded wobble."""
        rig = self.config.rig
        key = f"{rig.seed}:{camera}:{round(azimuth_deg * 1000)}".encode()
        rng = np.random.default_rng(zlib.crc32(key))
        a = np.deg2rad(azimuth_deg)
        centre = np.array([rig.radius_mm * np.cos(a), rig.radius_mm * np.sin(a),
                           rig.camera_heights_mm[camera]]) + rng.normal(0, rig.wobble_mm, 3)
        nominal = Pose.look_at(centre, np.array([0.0, 0.0, rig.aim_z_mm]))
        R = rotation_vector(np.deg2rad(rng.normal(0, rig.wobble_deg, 3))) @ nominal.R
        return Pose(R=R, t=-R @ centre)

    def render_current_view(self, scale: float = 0.1, camera: int | None = None) -> np.ndarray:
        """What the camera on the stage sees now: uint8 H×W grayscale."""
        from tests.fakes.render import render_view
        return render_view(self, self.camera_pose(camera or 0, self.stage_angle_deg()), scale)


def build_specimen(config: WorldConfig, axial_strain: float, volume_mm3: float,
                   slip_mm: float) -> SpecimenGeometry:
    """The specimen's shape for a soil state: height from the axial strain, slip from the
    shear band, and a barrel whose amplitude makes the integrated soil volume equal ``volume_mm3``.

    A rigid specimen (``config.soil == "rigid"``) gets no barrel: its shape is the configured
    one (a plain cylinder unless ``prep_bulge_mm`` with e2/e3 give it a machined imperfection)
    and its volume is that shape's integral; ``volume_mm3`` is unused. Its soil model
    (``RigidSpecimen``) already keeps the axial strain and slip at 0, but the barrel solve is
    not redundant: it would fit the shape to the model's π/4·D²·H and so cancel a machined
    imperfection (the default specimen as "rigid": bulge −0.05 mm, radius 0.056 mm off); on the
    plain steel cylinder it gives the same shape to 4e-15 mm."""
    sp = config.specimen
    R0, H0 = sp.diameter_mm / 2, sp.height_mm
    dip, az = np.deg2rad(sp.band_dip_deg), np.deg2rad(sp.band_azimuth_deg)
    m = np.array([np.sin(dip) * np.cos(az), np.sin(dip) * np.sin(az), np.cos(dip)])  # plane normal
    u = np.array([np.cos(dip) * np.cos(az), np.cos(dip) * np.sin(az), -np.sin(dip)])  # down-dip, ⟂ m
    H = H0 * (1 - axial_strain)
    Hb = H - slip_mm * u[2]
    base = dict(R0=R0, H0=H0, t0=sp.membrane_mm, Hb=Hb, bulge=0.0, prep=sp.prep_bulge_mm,
                e2=sp.e2, phi2=np.deg2rad(sp.phi2_deg), e3=sp.e3, phi3=np.deg2rad(sp.phi3_deg),
                slip=slip_mm, band_point=np.array([0.0, 0.0, sp.band_z_mm]), band_normal=m,
                band_slip_dir=u, band_width=sp.band_width_mm,
                origin=np.array([sp.eccentricity_mm[0], sp.eccentricity_mm[1], 0.0]),
                R=rotation_xy(sp.tilt_deg), pedestal_radius=R0 + sp.membrane_mm,
                pedestal_height=sp.pedestal_height_mm, cap_radius=R0 + sp.membrane_mm,
                cap_height=sp.cap_height_mm, ram_radius=sp.ram_radius_mm)
    if config.soil == "rigid":
        return SpecimenGeometry(**base)
    # V(b) is exactly quadratic in the amplitude b = bulge + prep: solve V(b) = volume.
    vols = [SpecimenGeometry(**{**base, "bulge": b - sp.prep_bulge_mm}).soil_volume() for b in (-1.0, 0.0, 1.0)]
    c2 = 0.5 * (vols[2] + vols[0]) - vols[1]
    c1 = 0.5 * (vols[2] - vols[0])
    c0 = vols[1] - volume_mm3
    b = 2 * c0 / (-c1 - np.sqrt(c1 * c1 - 4 * c2 * c0)) if c2 != 0 else -c0 / c1
    return SpecimenGeometry(**{**base, "bulge": float(b) - sp.prep_bulge_mm})


def default_world(clock: SimClock | None = None, soil: str = "sand", layout: str | TargetLayout = "charuco",
                  config: WorldConfig | None = None) -> World:
    """The embedded demo world: sheared-sand specimen in the paper's 6.5" cell (``soil``:
    "sand", "unsaturated" or "rigid"; a ``config`` of its own for any other world)."""
    from dataclasses import replace
    config = config or WorldConfig()
    if soil != config.soil:
        config = replace(config, soil=soil)
    if isinstance(layout, str):
        if layout not in ("charuco", "aruco"):
            raise ValueError(f"layout {layout!r}: expected 'charuco', 'aruco' or a TargetLayout")
        layout = TargetLayout(membrane_style=layout)
    return World(config=config, layout=layout, clock=clock)


@dataclass(frozen=True)
class Procedure:
    """A test run before the photographs: ramp the cell to ``cell_kPa`` and wait ``settle_s``;
    then, if ``shear_mm`` > 0, shear at ``rate_mm_per_min``; then shut drainage (nothing moves
    while the photographs are taken)."""

    cell_kPa: float = 0.0
    settle_s: float = 60.0
    shear_mm: float = 0.0
    rate_mm_per_min: float = 1.0

    def run(self, world: World, clock: SimClock) -> None:
        world.set_pressure_target("cell", self.cell_kPa)
        ramp_s = abs(self.cell_kPa) / world.config.devices.ramp_kPa_per_s
        clock.advance(ramp_s + self.settle_s)
        if self.shear_mm > 0:
            world.set_platen_rate(self.rate_mm_per_min)
            clock.advance(self.shear_mm / self.rate_mm_per_min * 60.0)
            world.set_platen_rate(0.0)
        world.set_valve_open(False)


# the sand's standard run: 100 kPa, 40 s after the 20 s ramp, 6 mm at 1 mm/min, valve shut
SHEARED_SAND = Procedure(cell_kPa=100.0, settle_s=40.0, shear_mm=6.0, rate_mm_per_min=1.0)


def sheared_world(style: str | TargetLayout = "charuco", displacement_mm: float = 6.0,
                  cell_kPa: float = 100.0) -> World:
    """The default sand specimen after ``SHEARED_SAND`` (with ``cell_kPa`` and a shear of
    ``displacement_mm``): the state a photo step finds it in (its own manual clock)."""
    from dataclasses import replace
    clock = SimClock(speed=None)
    world = default_world(clock=clock, layout=style)
    replace(SHEARED_SAND, cell_kPa=float(cell_kPa), shear_mm=float(displacement_mm)).run(world, clock)
    return world


def load_world(world_toml: str | Path | None, targets_toml: str | Path | None,
               clock: SimClock | None = None) -> World:
    """A world from config files (either may be None for the embedded default)."""
    from photosoil_lab.config import load_config
    config = load_config(world_toml, WorldConfig) if world_toml else WorldConfig()
    layout = load_config(targets_toml, TargetLayout) if targets_toml else TargetLayout()
    return World(config=config, layout=layout, clock=clock)
