"""Local membrane strains (recon/strain.py): imposed deformations of target sets are recovered.

Synthetic sets: ChArUco corners on a tilted, offset cylinder, deformed by closed-form maps.
World sets: the simulated triaxial test's true target positions before and after shearing.
"""
from __future__ import annotations

from pathlib import Path
import json

import cv2
import numpy as np
import pytest

from recon.strain import StrainField, fit_axis, local_strains, material_coordinates
from recon.strain_maps import shape_image, strain_map_image
from recon.targets import TargetLayout

LAYOUT = TargetLayout()                      # ChArUco sheet 24 × 14 squares, wraps once
SHEET = LAYOUT.membrane_charuco
RADIUS = SHEET.width_mm / (2 * np.pi)        # unstretched radius: the sheet wraps exactly once
TILT = np.array([[1.0, 0, 0], [0, np.cos(0.02), -np.sin(0.02)], [0, np.sin(0.02), np.cos(0.02)]])
ORIGIN = np.array([0.8, -0.5, 3.0])


def material() -> tuple[list[str], np.ndarray]:
    keys = [f"corner:{i}" for i in range((SHEET.squares_x - 1) * (SHEET.squares_y - 1))]
    mat, _, _ = material_coordinates(keys, LAYOUT)
    return keys, np.array([mat[k] for k in keys])


def on_cylinder(XZ: np.ndarray, radius: float, z_scale: float = 1.0) -> np.ndarray:
    """Specimen-frame points of material (X, Z) on a cylinder, heights scaled about Z = 0."""
    th = XZ[:, 0] / RADIUS
    return np.stack([radius * np.cos(th), radius * np.sin(th), XZ[:, 1] * z_scale], axis=1)


def to_global(p: np.ndarray) -> np.ndarray:
    return p @ TILT.T + ORIGIN


def as_dict(keys, pts):
    return {k: p for k, p in zip(keys, pts)}


def green(stretch: float) -> float:
    return 0.5 * (stretch * stretch - 1.0)


# ---- synthetic ------------------------------------------------------------------------------
def test_uniform_stretch_of_a_cylinder_is_recovered_exactly():
    keys, XZ = material()
    ref = as_dict(keys, to_global(on_cylinder(XZ, RADIUS)))
    cur = as_dict(keys, to_global(on_cylinder(XZ, RADIUS * 1.03, z_scale=0.95)))
    field = local_strains(ref, cur, LAYOUT)                  # axis fitted in each set
    assert isinstance(field, StrainField) and field.vertical.shape == (48, 72)
    assert np.isfinite(field.vertical).all()
    np.testing.assert_allclose(field.vertical, green(0.95), atol=1e-6)
    np.testing.assert_allclose(field.circumferential, green(1.03), atol=1e-6)
    np.testing.assert_allclose(field.shear, 0.0, atol=1e-6)
    vc = np.array(list(field.at_targets.values()))
    assert len(vc) == len(keys)
    np.testing.assert_allclose(vc, [[green(0.95), green(1.03)]] * len(keys), atol=1e-6)

    eng = local_strains(ref, cur, LAYOUT, measure="engineering", grid=(36, 20),
                        axis_point=ORIGIN, axis_dir=TILT[:, 2])
    assert eng.vertical.shape == (20, 36)
    np.testing.assert_allclose(eng.vertical, -0.05, atol=1e-6)
    np.testing.assert_allclose(eng.circumferential, 0.03, atol=1e-6)


def test_fit_axis_recovers_a_tilted_cylinder():
    _, XZ = material()
    p, d, r = fit_axis(to_global(on_cylinder(XZ, RADIUS)))
    assert r == pytest.approx(RADIUS, abs=1e-8)
    np.testing.assert_allclose(d, TILT[:, 2], atol=1e-9)
    np.testing.assert_allclose(np.cross(p - ORIGIN, d), 0.0, atol=1e-7)


# Nodal averaging then linear interpolation spread a step over two triangles each side.
REACH = 2.5 * SHEET.square_mm


def band_distance(theta_deg, z_mm, normal, point):
    th = np.deg2rad(theta_deg)[None, :]
    p = np.stack(np.broadcast_arrays(RADIUS * np.cos(th), RADIUS * np.sin(th), z_mm[:, None]), -1)
    return (p - point) @ normal


def test_a_slip_on_an_inclined_plane_shows_as_a_band():
    keys, XZ = material()
    p0 = on_cylinder(XZ, RADIUS)
    dip, az = np.deg2rad(55.0), np.deg2rad(30.0)
    m = np.array([np.sin(dip) * np.cos(az), np.sin(dip) * np.sin(az), np.cos(dip)])
    u = np.array([np.cos(dip) * np.cos(az), np.cos(dip) * np.sin(az), -np.sin(dip)])   # down-dip
    point = np.array([0.0, 0.0, 68.0])
    above = (p0 - point) @ m > 0
    p1 = p0 + 2.0 * above[:, None] * u                        # the upper block slides 2 mm
    field = local_strains(as_dict(keys, to_global(p0)), as_dict(keys, to_global(p1)), LAYOUT)
    d = band_distance(field.theta_deg, field.z_mm, m, point)
    near, far = np.abs(d) < 4.0, np.abs(d) > REACH
    shear, vertical = np.abs(field.shear), np.abs(field.vertical)
    assert np.nanmax(shear[near]) > 0.03
    assert np.nanmax(shear[near]) > 20 * np.nanmax(shear[far])
    assert np.nanmax(vertical[near]) > 20 * np.nanmax(vertical[far])


def test_a_hole_in_the_targets_is_left_blank():
    keys, XZ = material()
    hole = (np.abs(XZ[:, 0] - 112.0) < 15.0) & (np.abs(XZ[:, 1] - 70.0) < 15.0)
    kept = [k for k, h in zip(keys, hole) if not h]
    pts = as_dict(keys, to_global(on_cylinder(XZ, RADIUS)))
    ref = {k: pts[k] for k in kept}
    field = local_strains(ref, ref, LAYOUT)
    iz = np.argmin(np.abs(field.z_mm - 70.0))
    it = np.argmin(np.abs(field.theta_deg - np.rad2deg(112.0 / RADIUS)))
    assert np.isnan(field.vertical[iz, it])
    assert np.nanmax(np.abs(field.vertical)) < 1e-9                  # no motion, no strain
    with pytest.raises(ValueError, match="membrane targets"):
        local_strains({"marker:999": np.zeros(3)}, {"marker:999": np.zeros(3)}, LAYOUT)


# ---- the simulated triaxial test (no /tmp data: runs in CI) --------------------------------
@pytest.fixture(scope="module")
def sheared_world():
    from tests.fakes.clock import SimClock
    from tests.fakes.truth import target_truth
    from tests.fakes.world import default_world

    world = default_world(clock=SimClock(speed=None))
    world.set_pressure_target("cell", 100)
    world.clock.advance(60)
    before = target_truth(world)
    world.set_platen_rate(1.0)
    world.clock.advance(600)                                  # 10 mm: past the peak
    after = target_truth(world)

    def corners(t):
        return {k: np.array(v["point"]) for k, v in t.items() if k.startswith("corner:")}
    return world, corners(before), corners(after)


def test_world_strains_match_the_specimen(sheared_world):
    world, before, after = sheared_world
    assert world.soil.post_peak_slip_mm > 0
    field = local_strains(before, after, world.layout)
    eng_vertical = np.sqrt(1 + 2 * field.vertical) - 1
    # the membrane is held at both ends: its mean shortening is the specimen's
    assert np.nanmean(eng_vertical) == pytest.approx(-world.soil.axial_strain, rel=0.1)
    mid = np.abs(field.z_mm - 0.5 * world.config.specimen.height_mm) < 10
    assert np.nanmin(field.circumferential[mid]) > 0            # bulge

    spec = world.specimen_geometry()
    z_pre_shear = field.z_mm * spec.Hb / spec.H0
    d = band_distance(field.theta_deg, z_pre_shear, spec.band_normal, spec.band_point)
    near, far = np.abs(d) < 4.0, np.abs(d) > REACH
    assert np.nanmax(np.abs(field.shear[near])) > 20 * np.nanmax(np.abs(field.shear[far]))
    dev = np.abs(field.vertical - np.nanmedian(field.vertical))
    assert np.nanmax(dev[near]) > 20 * np.nanmax(dev[far])


def test_images_are_drawn(sheared_world, tmp_path):
    world, before, after = sheared_world
    field = local_strains(before, after, world.layout)
    for which in ("vertical", "circumferential", "shear"):
        img = strain_map_image(field, which, width_px=900)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[1] == 900 and img.shape[2] == 3
        assert img.shape[0] > 150 and img.std() > 10
    path = tmp_path / "vertical.png"
    assert cv2.imwrite(str(path), strain_map_image(field))
    assert cv2.imread(str(path)).shape == strain_map_image(field).shape
    values = {k: v[0] for k, v in field.at_targets.items()}
    shape = shape_image(after, values, size_px=500)
    assert shape.dtype == np.uint8 and shape.shape[0] == 500 and shape.std() > 10
    plain = shape_image(after)
    assert plain.shape == (700, 700, 3)
    with pytest.raises(ValueError, match="which"):
        strain_map_image(field, "volumetric")


# ---- rendered data sets (truth only; skipped without /tmp/ds) ---------------------------------
DS = Path("/tmp/ds")


@pytest.mark.skipif(not (DS / "charuco_q_d0" / "truth.json").exists()
                    or not (DS / "charuco_q_d6" / "truth.json").exists(), reason="no /tmp/ds sets")
def test_data_set_truths_d0_to_d6():
    def load(name):
        t = json.loads((DS / name / "truth.json").read_text())
        return t, {k: np.array(v["point"]) for k, v in t["targets"].items() if k.startswith("corner:")}
    t0, ref = load("charuco_q_d0")
    t6, cur = load("charuco_q_d6")
    field = local_strains(ref, cur, LAYOUT)
    eng = np.sqrt(1 + 2 * field.vertical) - 1
    expected = -(t6["specimen"]["axial_strain"] - t0["specimen"]["axial_strain"])
    assert np.nanmean(eng) == pytest.approx(expected, rel=0.1)


# ---- ArUco grid: targets lost where the band cuts through them ---------------------------------
def _aruco_truth(displacement_mm: float):
    from tests.fakes.clock import SimClock
    from tests.fakes.truth import target_truth
    from tests.fakes.world import default_world

    world = default_world(clock=SimClock(speed=None), layout="aruco")
    world.set_pressure_target("cell", 100)
    world.clock.advance(60)
    world.set_platen_rate(1.0)
    world.clock.advance(60 * displacement_mm)
    points = {}
    for k, v in target_truth(world).items():
        if v["group"] == "membrane":                     # keyed as the reconstruction keys them
            corners = np.array(v["corners"])
            points[k] = corners.mean(axis=0)
            points.update({f"{k}:{j}": c for j, c in enumerate(corners)})
    return world, points


def test_aruco_markers_lost_in_the_shear_band_are_bridged_not_blanked():
    """Rendered and reconstructed at 8 mm, 17 of the 22 markers within 5 mm of the band plane
    were not measured (the slip cuts them). The map must still span the band and keep the
    specimen's shortening; a hole of several markers in a row each way stays blank."""
    before_world, before = _aruco_truth(4.0)
    world, after = _aruco_truth(8.0)
    layout = world.layout
    g = layout.membrane_aruco
    spec = world.specimen_geometry()
    r0 = spec.R0 + spec.t0
    heights = g.ring_heights_mm()

    def band_d(i):
        ring, col = divmod(i - g.first_id, g.columns)
        th = np.deg2rad(g.theta0_deg) + 2 * np.pi * col / g.columns
        p = np.array([r0 * np.cos(th), r0 * np.sin(th), heights[ring] * spec.Hb / spec.H0])
        return (p - spec.band_point) @ spec.band_normal

    cut = {i for i in g.ids if abs(band_d(i)) < 5.0}
    assert len(cut) > 15
    measured = {k: p for k, p in after.items() if int(k.split(":")[1]) not in cut}
    field = local_strains(before, measured, layout)
    expected = spec.height / before_world.specimen_geometry().height - 1
    d = band_distance(field.theta_deg, field.z_mm * spec.Hb / spec.H0, spec.band_normal, spec.band_point)
    assert np.isfinite(field.vertical).all()                      # nothing blank, band included
    assert np.nanmean(np.sqrt(1 + 2 * field.vertical) - 1) == pytest.approx(expected, rel=0.06)
    near = np.abs(d) < 4.0
    assert np.nanmax(np.abs(field.shear[near])) > 20 * np.nanmax(np.abs(field.shear[np.abs(d) > 40.0]))

    # three rings × three columns lost: no target within two pitches of the middle one
    block = {g.first_id + r * g.columns + c for r in (4, 5, 6) for c in (7, 8, 9)}
    holed = {k: p for k, p in after.items() if int(k.split(":")[1]) not in block}
    field = local_strains(before, holed, layout)
    iz = np.argmin(np.abs(field.z_mm - heights[5]))
    it = np.argmin(np.abs(field.theta_deg - (g.theta0_deg + 360.0 * 8 / g.columns)))
    assert np.isnan(field.vertical[iz, it])
