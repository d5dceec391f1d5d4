"""Benchmark scenarios of the simulated world: a rigid steel cylinder, an eccentric tilted
specimen, unseen layouts — and the config files the product is given for them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from photosoil_lab.config import load_config
from recon.rig import RigGeometry
from recon.targets import TargetLayout
from tests.benchmarks.scenario_sets import STAMP, StaleSet, render, stamp_checked
from tests.benchmarks.scenarios import SCENARIOS, STEEL_VOLUME_MM3, write_product_files, world_of
from tests.fakes.truth import target_truth


def _steel(kPa: int, style: str = "aruco"):
    return world_of(SCENARIOS[f"steel_{style}_{kPa}"])


def test_the_steel_cylinder_is_the_papers_volume_and_does_not_change_under_pressure():
    w0, w600 = _steel(0), _steel(600)
    g0, g600 = w0.specimen_geometry(), w600.specimen_geometry()
    R, H = g0.R0, g0.H0
    assert abs(g0.soil_volume() / (np.pi * R * R * H) - 1) < 1e-9          # an exact cylinder
    assert abs(g0.soil_volume() / STEEL_VOLUME_MM3 - 1) < 1e-4             # paper: 222.039 cm³
    assert g600.soil_volume() == g0.soil_volume() and g600.height == g0.height
    assert g600.bulge == 0.0 and g600.slip == 0.0
    assert w600.soil.volume_mm3 == w600.soil.volume0_mm3
    assert w600.controller_volume_mm3("back") == w0.controller_volume_mm3("back")


def test_the_4_inch_cell_grows_about_0_3_mm_at_600_kPa_while_the_steel_stays():
    r = {kPa: np.sqrt(_steel(kPa).cell_geometry().outer.C) for kPa in (0, 600)}
    assert abs(r[0] - 50.8) < 1e-9
    assert 0.25 < r[600] - r[0] < 0.35


def test_a_rigid_specimen_is_not_shortened_by_the_platen():
    w = _steel(0)
    before = w.specimen_geometry()
    w.set_platen_rate(1.0)
    w.clock.advance(120)
    after = w.specimen_geometry()
    assert w.platen_displacement_mm() > 1.9                    # the platen did move
    assert w.soil.axial_strain == 0.0 and w.soil.volume_mm3 == w.soil.volume0_mm3
    assert after.height == before.height and after.soil_volume() == before.soil_volume()


def test_steel_targets_are_printed_on_the_steel_surface():
    w = _steel(400)
    spec = w.specimen_geometry()
    truth = target_truth(w)
    for group, radius in (("membrane", spec.R0), ("pedestal", spec.R0), ("cap", spec.R0)):
        pts = np.array([t["centre"] for t in truth.values() if t["group"] == group])
        p = spec.to_specimen(pts)
        assert np.allclose(np.hypot(p[:, 0], p[:, 1]), radius, atol=1e-9)
    assert sum(t["group"] == "membrane" for t in truth.values()) == 336     # 21 × 16
    assert sum(t["group"] == "cell" for t in truth.values()) == 214         # 2 × 39 + 8 × 17


def test_the_eccentric_specimen_is_4_mm_off_the_tilted_cells_axis():
    w = world_of(SCENARIOS["eccentric_charuco"])
    spec, cell = w.specimen_geometry(), w.cell_geometry()
    p = cell.to_local(spec.origin[None, :])[0]     # pedestal-face centre in the cell's frame
    assert abs(np.hypot(p[0], p[1]) - 4.0) < 0.05
    tilt = lambda R: np.degrees(np.arccos(R[2, 2]))   # noqa: E731
    assert abs(tilt(spec.R) - 1.0) < 0.05 and abs(tilt(cell.R) - 0.5) < 0.05
    assert spec.slip > 0 and spec.bulge > 0        # the sheared sand


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_product_files_read_back_and_hold_only_nominal_geometry(name, tmp_path):
    sc = SCENARIOS[name]
    paths = write_product_files(sc, tmp_path)
    assert load_config(paths["targets"], TargetLayout) == sc.layout
    rig = load_config(paths["rig"], RigGeometry)
    assert rig == sc.rig
    assert rig.cell.axis_xy_mm == (0.0, 0.0)                  # the true offset is not known
    assert rig.cell.outer_radius_mm == sc.world.cell.outer_radius_mm   # catalogue size, no expansion
    # the catalogue wall and handbook indices, not the world's tube (within tolerance of them)
    assert 0.02 <= abs(rig.cell.wall_mm - sc.world.cell.wall_mm) <= 0.05
    assert rig.cell.n_acrylic != sc.world.cell.n_acrylic and rig.cell.n_air != sc.world.cell.n_air
    assert rig.cell.z_range_mm == tuple(float(round(z)) for z in rig.cell.z_range_mm)   # to the mm


def test_unseen_layouts_differ_from_the_shipped_ones():
    shipped = TargetLayout()
    for name in ("unseen_aruco4x4", "unseen_charuco6x6"):
        L = SCENARIOS[name].layout
        assert L.dictionary != shipped.dictionary
        assert L.pedestal != shipped.pedestal and L.cap != shipped.cap and L.cell != shipped.cell
        assert L.control != shipped.control and L.membrane != shipped.membrane
    assert len(world_of(SCENARIOS["unseen_aruco4x4"]).stations) == 54
    assert len(world_of(SCENARIOS["unseen_charuco6x6"]).stations) == 60


@pytest.mark.parametrize("name", ["steel_charuco_0", "eccentric_aruco", "unseen_aruco4x4",
                                  "unseen_charuco6x6"])
def test_every_camera_frames_the_specimen_and_most_cell_stickers(name):
    # straight lines of sight (refraction moves water targets by far less than the margins)
    sc = SCENARIOS[name]
    w = world_of(sc)
    cam = w.camera_model()
    truth = target_truth(w)
    for c in range(len(sc.world.rig.camera_heights_mm)):
        st = next(s for s in w.stations if s.camera == c)
        pose = w.camera_pose(st.camera, st.azimuth_deg)
        for group, need in (("membrane", 1.0), ("pedestal", 1.0), ("cap", 1.0), ("cell", 0.85)):
            pts = np.array([np.array(t["corners"]).reshape(-1, 3) if "corners" in t else [t["point"]]
                            for t in truth.values() if t["group"] == group], dtype=object)
            P = np.vstack(list(pts)).astype(float)
            uv = pose.project(cam, P)
            inside = (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
            assert inside.mean() >= need, (name, c, group, inside.mean())



def _tiny(sc, **cell):
    """The scenario photographed from 2 stations, with the cell's config changed by ``cell``."""
    w = sc.world
    rig = dataclasses.replace(w.rig, stations=2, camera_heights_mm=w.rig.camera_heights_mm[:1])
    return dataclasses.replace(sc, world=dataclasses.replace(w, rig=rig, cell=dataclasses.replace(w.cell, **cell)))


def test_a_cached_set_is_used_only_if_its_photos_are_the_scenarios(tmp_path):
    sc = _tiny(SCENARIOS["steel_aruco_0"])
    render(sc, 0.05, tmp_path)
    assert (tmp_path / STAMP).exists() and len(list(tmp_path.glob("img_*.png"))) == 2
    (tmp_path / "rig.geometry.toml").unlink()
    render(sc, 0.05, tmp_path)                                   # cached and matching: files again
    assert (tmp_path / "rig.geometry.toml").exists()
    thicker = _tiny(SCENARIOS["steel_aruco_0"], wall_mm=sc.world.cell.wall_mm + 0.03)
    with pytest.raises(StaleSet, match=r"cell\.wall_mm.*--rerender"):
        render(thicker, 0.05, tmp_path)
    with pytest.raises(StaleSet):
        render(sc, 0.1, tmp_path)                                # another scale: other pixels
    (tmp_path / STAMP).unlink()                                  # as rendered before stamps
    with pytest.raises(StaleSet, match="--stamp"):
        render(sc, 0.05, tmp_path)
    with pytest.raises(StaleSet, match="cell"):                  # truth.json shows the other wall
        stamp_checked(thicker, 0.05, tmp_path)
    noisier = dataclasses.replace(sc, world=dataclasses.replace(
        sc.world, render=dataclasses.replace(sc.world.render, noise_dn=2.0)))
    with pytest.raises(StaleSet, match="pixels differ"):          # same truth, other photos
        stamp_checked(noisier, 0.05, tmp_path)
    stamp_checked(sc, 0.05, tmp_path)
    render(sc, 0.05, tmp_path)


def test_a_set_of_another_world_is_judged_only_when_the_difference_is_accepted(tmp_path):
    """``--accept-world cell.wall_mm``: a set stamped with another wall is used (and the
    difference returned); another layout is refused even then."""
    import dataclasses
    from tests.benchmarks.scenario_sets import StaleSet, check_stamp, write_stamp
    from tests.benchmarks.scenarios import SCENARIOS
    sc = SCENARIOS["steel_charuco_0"]
    other_wall = dataclasses.replace(sc, world=dataclasses.replace(
        sc.world, cell=dataclasses.replace(sc.world.cell, wall_mm=sc.world.cell.wall_mm + 0.02)))
    write_stamp(other_wall, 0.5, tmp_path, "test")
    with pytest.raises(StaleSet):
        check_stamp(sc, 0.5, tmp_path)
    diff = check_stamp(sc, 0.5, tmp_path, accept_world=("cell.wall_mm",))
    assert len(diff) == 1 and diff[0].startswith("world.cell.wall_mm:")
    other_layout = dataclasses.replace(other_wall, layout=dataclasses.replace(
        sc.layout, dictionary="DICT_4X4_1000"))
    write_stamp(other_layout, 0.5, tmp_path, "test")
    with pytest.raises(StaleSet):
        check_stamp(sc, 0.5, tmp_path, accept_world=("cell.wall_mm",))


def test_the_water_index_pair_differs_only_in_the_water():
    a, b = SCENARIOS["water_index_charuco"], SCENARIOS["water_index_charuco_ref"]
    assert a.world.cell.n_water - a.rig.cell.n_water == pytest.approx(1e-4)
    assert b.world.cell.n_water == b.rig.cell.n_water
    same = dataclasses.replace(a.world, cell=dataclasses.replace(a.world.cell,
                                                                n_water=b.world.cell.n_water))
    assert same == b.world and a.layout == b.layout and a.rig == b.rig
