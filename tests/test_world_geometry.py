"""The simulated world's geometry: true volumes, shear band, material targets, cell response."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.polynomial.legendre import leggauss
from scipy.optimize import brentq

from tests.fakes.clock import SimClock
from tests.fakes.specimen import integrate_volume
from tests.fakes.world import build_specimen, default_world
from tests.fakes.world_config import WorldConfig


def test_volume_of_a_plain_cylinder_matches_the_closed_form():
    R, H = 35.5, 137.0
    v = integrate_volume(lambda th, z: R + 0 * th + 0 * z, 0.0, H)
    assert abs(v / (np.pi * R * R * H) - 1) < 1e-7


def test_volume_of_a_plain_barrel_matches_the_closed_form():
    # paraboloid of revolution: r(z) = R + a (1 − s²), s = 2z/H − 1  →  V = πH (R² + 4Ra/3 + 8a²/15)
    R, H, a = 35.5, 137.0, 2.7
    v = integrate_volume(lambda th, z: R + a * (1 - (2 * z / H - 1) ** 2) + 0 * th, 0.0, H)
    exact = np.pi * H * (R * R + 4 * R * a / 3 + 8 * a * a / 15)
    assert abs(v / exact - 1) < 1e-7


def _specimen(axial_strain=0.05, volume_ratio=1.01, slip=0.0):
    cfg = WorldConfig()
    sp = cfg.specimen
    v0 = np.pi * (sp.diameter_mm / 2) ** 2 * sp.height_mm
    return build_specimen(cfg, axial_strain, v0 * volume_ratio, slip)


def test_true_volume_of_the_specimen_surface_matches_its_closed_form():
    # r = R0 + b sin²(πξ) P(θ), P = 1 + e2 cos2(θ−φ2) + e3 cos3(θ−φ3):
    # V = π Hb [R0² + R0 b + (3/8) b² (1 + (e2² + e3²)/2)]
    g = _specimen()
    b = g.bulge + g.prep
    exact = np.pi * g.Hb * (g.R0 ** 2 + g.R0 * b + 3 / 8 * b * b * (1 + (g.e2 ** 2 + g.e3 ** 2) / 2))
    assert abs(g.soil_volume() / exact - 1) < 1e-7
    assert g.bulge > 0.5   # a 5 % shortening at +1 % volume does bulge


@pytest.mark.parametrize("eps_a, ratio", [(0.0, 1.0), (0.02, 0.997), (0.11, 1.03), (0.02, 0.95)])
def test_geometry_reproduces_the_volume_it_was_built_for(eps_a, ratio):
    g = _specimen(eps_a, ratio)
    target = np.pi * g.R0 ** 2 * g.H0 * ratio
    assert abs(g.soil_volume() / target - 1) < 1e-9
    assert abs(g.height - g.H0 * (1 - eps_a)) < 1e-9


def test_a_rigid_specimen_keeps_its_machined_shape_whatever_volume_it_is_given():
    # the default specimen as "rigid": a 0.05 mm machined barrel with n = 2, 3 harmonics. The
    # barrel solve would fit it to the volume given (its soil model's π R² H) and cancel it.
    cfg = dataclasses.replace(WorldConfig(), soil="rigid")
    sp = cfg.specimen
    cylinder = np.pi * (sp.diameter_mm / 2) ** 2 * sp.height_mm
    g = build_specimen(cfg, 0.0, cylinder, 0.0)
    assert g.bulge == 0.0 and g.prep == sp.prep_bulge_mm
    assert g.soil_volume() / cylinder - 1 > 1e-3          # the barrel's +0.14 %, not fitted away


def _brute_force_deformed_volume(g, n_z=600, n_theta=256):
    """Volume of the *deformed* soil body, sliced in deformed coordinates: for each height and
    azimuth, the boundary radius is found by root-finding on the soil surface pulled back
    through the shear map. Independent of the pre-shear integral the world reports."""
    H = g.height
    edges = np.linspace(0.0, H, n_z + 1)
    xg, wg = leggauss(4)
    theta = np.arange(n_theta) * 2 * np.pi / n_theta
    total = 0.0
    for z0, z1 in zip(edges[:-1], edges[1:]):
        for x, w in zip(xg, wg):
            z = 0.5 * (z1 - z0) * x + 0.5 * (z1 + z0)
            r2 = []
            for th in theta:
                def f(rho):
                    p = np.array([[rho * np.cos(th), rho * np.sin(th), z]])
                    q = g.unshear(p)[0]
                    return np.hypot(q[0], q[1]) - g.soil_radius(np.arctan2(q[1], q[0]), q[2])
                r2.append(brentq(f, 20.0, 60.0, xtol=1e-12) ** 2)
            total += 0.5 * (z1 - z0) * w * 0.5 * np.mean(r2) * 2 * np.pi
    return total


@pytest.mark.timeout(120)
def test_shear_band_offsets_the_surface_but_keeps_the_volume():
    g = _specimen(0.09, 1.025, slip=3.0)
    # the slip is real: points above the band moved by ~3 mm, points below did not
    top = g.shear(np.array([[0.0, 0.0, g.Hb - 5]]))[0] - np.array([0.0, 0.0, g.Hb - 5])
    bottom = g.shear(np.array([[0.0, 0.0, 5.0]]))[0] - np.array([0.0, 0.0, 5.0])
    assert abs(np.linalg.norm(top) - 3.0) < 1e-6 and np.linalg.norm(bottom) < 1e-6
    v = _brute_force_deformed_volume(dataclasses.replace(g), n_z=100, n_theta=64)
    assert abs(v / g.soil_volume() - 1) < 2e-6


def test_targets_are_material_points_on_the_membrane_surface():
    w = default_world(layout="aruco")
    from tests.fakes.truth import target_truth
    spec = w.specimen_geometry()
    pts = np.array([t["centre"] for t in target_truth(w).values() if t["group"] == "membrane"])
    f, part, _ = spec.implicit(spec.to_specimen(pts))
    assert np.abs(f).max() < 1e-9 and np.all(part == 0)
    # membrane targets sit outside the soil by the membrane thickness
    p0 = spec.unshear(spec.to_specimen(pts))
    th = np.arctan2(p0[:, 1], p0[:, 0])
    gap = np.hypot(p0[:, 0], p0[:, 1]) - spec.soil_radius(th, p0[:, 2])
    assert np.allclose(gap, spec.t0, atol=0.02)


def test_sheared_sand_bulges_and_its_volume_follows_the_soil_model():
    clock = SimClock(speed=None)
    w = default_world(clock=clock)
    w.set_pressure_target("cell", 100.0)
    clock.advance(60)
    w.set_platen_rate(1.0)
    ring_before = w.specimen_geometry().soil_radius(0.0, 68.5)
    for _ in range(12):
        clock.advance(60)   # 12 mm of displacement in 1-minute steps
        g = w.specimen_geometry()
        assert abs(g.soil_volume() / w.soil.volume_mm3 - 1) < 1e-9
    g = w.specimen_geometry()
    assert g.soil_radius(0.0, g.Hb / 2) > ring_before + 1.0
    assert g.slip > 0.5            # post-peak localisation has formed
    assert abs(w.platen_displacement_mm() - 12.0) < 1e-6


def test_cell_expands_with_pressure_and_creeps_at_constant_pressure():
    clock = SimClock(speed=None)
    w = default_world(clock=clock)
    r0 = np.sqrt(w.cell_geometry().outer.C)
    w.set_pressure_target("cell", 600.0)
    clock.advance(600)              # the controller has ramped there
    r1 = np.sqrt(w.cell_geometry().outer.C)
    clock.advance(12 * 3600)
    r2 = np.sqrt(w.cell_geometry().outer.C)
    assert 0.25 < r1 - r0 < 0.40   # paper Table 4: ~0.3 mm at 600 kPa
    assert r2 - r1 > 0.02          # creep at constant pressure
    # Lamé: the bore expands more than the outside, so the wall thins a little under pressure
    g = w.cell_geometry()
    thinning = w.config.cell.wall_mm - (np.sqrt(g.outer.C) - np.sqrt(g.inner.C))
    assert 0.005 < thinning < 0.05


def test_shut_valve_stops_the_burette_and_the_stage_reaches_its_target():
    clock = SimClock(speed=None)
    w = default_world(clock=clock)
    w.set_pressure_target("cell", 100.0)
    clock.advance(60)
    w.set_platen_rate(1.0)
    clock.advance(120)
    w.set_platen_rate(0.0)
    w.set_valve_open(False)
    burette = w.controller_volume_mm3("back")
    w.set_platen_rate(0.5)
    clock.advance(60)
    assert w.controller_volume_mm3("back") == burette
    w.set_stage_target_deg(90.0)
    assert not w.stage_in_position()
    clock.advance(10)
    assert w.stage_in_position() and abs(w.stage_angle_deg() - 90) < 1e-9


def test_camera_stations_are_perturbed_but_repeatable():
    w = default_world()
    st = w.stations[3]
    p1 = w.camera_pose(st.camera, st.azimuth_deg)
    p2 = w.camera_pose(st.camera, st.azimuth_deg)
    assert np.array_equal(p1.R, p2.R)
    a = np.deg2rad(st.azimuth_deg)
    nominal = np.array([700 * np.cos(a), 700 * np.sin(a), w.config.rig.camera_heights_mm[st.camera]])
    offset = np.linalg.norm(p1.centre - nominal)
    assert 0.05 < offset < 15.0
    assert len(w.stations) == 48
