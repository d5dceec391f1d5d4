"""Ray tracing through the cell, the forward model back out, and triangulation.

Closed forms first (Snell's sine law, the invariants of a straight tube, the pinhole limit);
then a synthetic scene with cameras at different ranges (ray distance vs reprojection); then
rendered photos: X-corners measured in the image (tests/fermat.py's measurement, which shares
nothing with recon) against this module's projection of the truth, and the 3D points
triangulated from them against the true points. ``pytest -s`` prints the figures.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.camera import CameraModel, Pose
from recon.cell import CellQuadric, tilt_rotation
from recon.refraction import (RefractiveIndices, pixel_rays, project_points,
                              project_through_cell, refract, trace_into_water)
from recon.triangulate import ray_distance_triangulate, refine_through_cell, water_ray_weights

NS = RefractiveIndices(1.000277, 1.491, 1.333)
DS = Path("/tmp/ds/charuco_q_d6")


def _cell(A=-4.0e-4, B=3.0e-3, r=82.6, tilt=(-0.005, 0.0035), wall=9.65):
    return CellQuadric(A, B, r * r, np.array([0.6, -0.4, 72.0]), tilt_rotation(*tilt), wall)


def _camera():
    return CameraModel(2464, 1632, 5480.0, 5480.0, 1231.5, 815.5, k1=-0.09, k2=0.12,
                       p1=2e-4, p2=-1.5e-4)


def _ring_cameras(n, ranges, heights, target=(0.0, 0.0, 65.0)):
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        rng_, z = ranges[k % len(ranges)], heights[k % len(heights)]
        poses.append(Pose.look_at(np.array([rng_ * np.cos(a), rng_ * np.sin(a), z]),
                                  np.array(target)))
    return poses


def _membrane_points(n, rng, radius=36.0):
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(5, 130, n)
    r = radius + 1.5 * np.sin(np.pi * z / 135)
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


def _sightings(points, poses, camera, cell, min_cos=0.35):
    """(image, point) pairs where the point faces the camera and projects into the image, with
    their exact pixels from the forward model."""
    I, J, UV = [], [], []
    for i, pose in enumerate(poses):
        v = pose.centre - points
        radial = points.copy()
        radial[:, 2] = 0
        cos = (v * radial).sum(1) / np.linalg.norm(v, axis=1) / np.linalg.norm(radial, axis=1)
        sel = np.nonzero(cos > min_cos)[0]
        uv = project_points(points[sel], camera, pose, cell, NS)
        inside = np.all(np.isfinite(uv), 1) & (uv[:, 0] > 0) & (uv[:, 0] < camera.width - 1) \
            & (uv[:, 1] > 0) & (uv[:, 1] < camera.height - 1)
        I += [i] * int(inside.sum())
        J += list(sel[inside])
        UV.append(uv[inside])
    return np.array(I), np.array(J), np.vstack(UV)


def _rays(camera, poses, I, uv):
    O = np.zeros((len(I), 3))
    D = np.zeros((len(I), 3))
    for i in np.unique(I):
        m = I == i
        O[m], D[m] = pixel_rays(camera, poses[i], uv[m])
    return O, D


# ----------------------------------------------------------------------------------------------
# Closed forms
# ----------------------------------------------------------------------------------------------
def test_refraction_obeys_the_sine_law_and_flags_total_internal_reflection():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    i = rng.normal(size=(200, 3))
    i /= np.linalg.norm(i, axis=1, keepdims=True)
    for n1, n2 in ((1.0, 1.491), (1.491, 1.333), (1.491, 1.0)):
        r, ok = refract(i, n, n1 / n2)
        cos_i = np.abs((i * n).sum(1))
        sin_i = np.sqrt(1 - cos_i ** 2)
        tir = n1 * sin_i / n2 > 1
        assert np.array_equal(~ok, tir)
        sin_r = np.linalg.norm(np.cross(r[ok], n[ok]), axis=1)
        assert np.allclose(n1 * sin_i[ok], n2 * sin_r, atol=1e-12)
        # coplanar with incident and normal, and on the far side of the interface
        assert np.allclose((np.cross(i[ok], n[ok]) * r[ok]).sum(1), 0, atol=1e-12)
        assert np.all(np.sign((r[ok] * n[ok]).sum(1)) == np.sign((i[ok] * n[ok]).sum(1)))


def test_straight_tube_conserves_axial_direction_and_angular_momentum():
    # a straight tube (A = B = 0) is invariant under shifts along and turns about its axis, so
    # n·d_axial and n·(x × d)_axial are the same in air and in water (Bouguer's invariant)
    cell = _cell(A=0.0, B=0.0)
    rng = np.random.default_rng(2)
    C = np.array([650.0, -80.0, 120.0])
    target = np.column_stack([rng.uniform(-60, 60, 300), rng.uniform(-60, 60, 300),
                              rng.uniform(0, 150, 300)])
    d = target - C
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q, w, ok = trace_into_water(C, d, cell, *NS)
    assert ok.sum() > 250
    a = cell.axis
    # moments about the axis line through the cell's centre
    L_air = NS.n_air * (np.cross(C - cell.centre, d[ok]) @ a)
    L_w = NS.n_water * (np.cross(q[ok] - cell.centre, w[ok]) @ a)
    assert np.allclose(NS.n_air * d[ok] @ a, NS.n_water * w[ok] @ a, atol=1e-12)
    assert np.allclose(L_air, L_w, atol=1e-9)
    r_in = np.linalg.norm(np.cross(q[ok] - cell.centre, a), axis=1)
    assert np.allclose(r_in, np.sqrt(cell.inner().C), atol=1e-9)


def test_with_unit_indices_the_forward_model_is_the_pinhole():
    cell = _cell()
    cam = _camera()
    pose = _ring_cameras(1, [650.0], [40.0])[0]
    P = _membrane_points(200, np.random.default_rng(3))
    uv = project_points(P, cam, pose, cell, (1.0, 1.0, 1.0))
    ok = np.all(np.isfinite(uv), 1)
    assert ok.sum() == len(P)  # every point inside reaches the camera (no occlusion model)
    assert np.allclose(uv, pose.project(cam, P), atol=1e-6)


def test_forward_model_inverts_the_backward_trace():
    cell = _cell()
    poses = _ring_cameras(3, [600.0, 900.0], [40.0, 120.0])
    P = _membrane_points(300, np.random.default_rng(4))
    for pose in poses:
        res = project_through_cell(P, pose.centre, cell, NS, with_jacobian=True)
        q, w, ok = trace_into_water(pose.centre, res.dirs_air, cell, *NS)
        v = P - q
        miss = np.linalg.norm(v - (v * w).sum(1, keepdims=True) * w, axis=1)
        assert np.all(res.valid == ok) and res.valid.mean() > 0.9
        assert np.nanmax(miss) < 1e-8
        # the analytic direction Jacobian against central differences
        h = 1e-4
        for k in range(3):
            Pp, Pm = P.copy(), P.copy()
            Pp[:, k] += h
            Pm[:, k] -= h
            num = (project_through_cell(Pp, pose.centre, cell, NS).dirs_air
                   - project_through_cell(Pm, pose.centre, cell, NS).dirs_air) / (2 * h)
            assert np.nanmax(np.abs(num - res.ddir_dpoint[:, :, k])) < 1e-8


def test_forward_model_keeps_to_the_tubes_height_range_like_the_backward_trace():
    """The compiled forward model (recon.refraction_kernels) and the array backward trace agree
    on which paths cross a wall beyond the tube's ends (z_range_mm), as on everything else."""
    from dataclasses import replace
    cell = replace(_cell(), z_range_mm=(20.0, 110.0))
    poses = _ring_cameras(2, [600.0], [0.0, 160.0])
    P = _membrane_points(400, np.random.default_rng(5))
    for pose in poses:
        res = project_through_cell(P, pose.centre, cell, NS)
        _, _, ok = trace_into_water(pose.centre, res.dirs_air, cell, *NS)
        free = project_through_cell(P, pose.centre, replace(cell, z_range_mm=None), NS)
        assert np.all(res.valid == ok)
        # the range costs paths (the same as without it where it is kept), and every path kept
        # crosses both walls within it
        assert not np.any(res.valid & ~free.valid) and 0.05 < np.mean(free.valid & ~res.valid) < 0.6
        assert np.allclose(res.dirs_air[res.valid], free.dirs_air[res.valid], atol=1e-12)
        z = np.concatenate([res.outer_points[res.valid, 2], res.inner_points[res.valid, 2]])
        assert np.all((z >= 20) & (z <= 110))


# ----------------------------------------------------------------------------------------------
# Triangulation on a synthetic scene
# ----------------------------------------------------------------------------------------------
def test_ray_distance_is_exact_on_exact_rays_and_refuses_too_few():
    rng = np.random.default_rng(6)
    P = rng.normal(size=(5, 3)) * 50
    idx = np.array([0, 0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 3])
    C = rng.normal(size=(len(idx), 3)) * 500
    d = P[idx] - C
    u = np.array([0.6, 0.0, 0.8])
    C[9:] = P[3] - np.array([300.0, 500.0, 700.0])[:, None] * u  # point 3: three parallel rays
    d[9:] = u
    res = ray_distance_triangulate(C, d, idx, 5)
    assert np.allclose(res.points[:2], P[:2], atol=1e-9)
    assert np.all(res.rms_ray_distance[:2] < 1e-9)
    assert np.all(np.isnan(res.points[2:])) and list(res.n_rays) == [3, 4, 2, 3, 0]
    assert "2 usable ray(s), need 3" in res.reason[2]
    assert "parallel" in res.reason[3]
    assert "0 usable" in res.reason[4]


def _scene(seed=7, n_points=400, ranges=(450.0, 1100.0)):
    cell = _cell()
    cam = _camera()
    poses = _ring_cameras(16, list(ranges), [30.0, 110.0, 70.0])
    P = _membrane_points(n_points, np.random.default_rng(seed))
    I, J, uv = _sightings(P, poses, cam, cell)
    return cell, cam, poses, P, I, J, uv


@pytest.mark.parametrize("noise_px", [0.05, 0.1])
def test_refinement_beats_ray_distance_with_cameras_at_different_ranges(noise_px):
    cell, cam, poses, P, I, J, uv0 = _scene()
    rng = np.random.default_rng(8)
    errs = {}
    scatter = []
    for rep in range(3):
        uv = uv0 + rng.normal(0, noise_px, uv0.shape)
        O, D = _rays(cam, poses, I, uv)
        q, w, ok = trace_into_water(O, D, cell, *NS)
        rt = ray_distance_triangulate(q, w, J, len(P))
        pr = project_through_cell(rt.points[J], O, cell, NS)
        wt = water_ray_weights(O, pr.outer_points, pr.inner_points, rt.points[J], NS)
        rtw = ray_distance_triangulate(q, w, J, len(P), weights=wt)
        ref = refine_through_cell(rt.points, I, J, uv, cam, poses, cell, NS)
        for name, X in (("ray distance", rt.points), ("weighted ray distance", rtw.points),
                        ("refined", ref.points)):
            errs.setdefault(name, []).append(X - P)
        scatter.append(ref.sigma)
    rms = {k: float(np.sqrt(np.nanmean(np.sum(np.concatenate(v) ** 2, 1)))) for k, v in errs.items()}
    predicted = float(np.sqrt(np.nanmean(np.sum(np.concatenate(scatter) ** 2, 1))))
    print(f"\nsynthetic, {len(P)} points, {len(I) / len(P):.1f} rays/point, cameras at 450 and "
          f"1100 mm, {noise_px} px noise: 3D RMS error " +
          ", ".join(f"{k} {v * 1e3:.2f} µm" for k, v in rms.items()) +
          f"; refined predicted σ {predicted * 1e3:.2f} µm; "
          f"posterior σ_px {ref.report['sigma_px_posterior']:.3f}")
    assert rms["refined"] < rms["ray distance"]
    assert rms["refined"] <= rms["weighted ray distance"] * 1.01
    assert 0.5 < predicted / rms["refined"] < 2.0
    assert ref.report["sigma_px_posterior"] == pytest.approx(noise_px, rel=0.1)
    assert ref.report["converged"]


@pytest.mark.parametrize("rig_wall", [8.0, 9.15, 9.65, 11.0])
def test_the_sightings_tell_which_wall_thickness_they_went_through(rig_wall):
    """Sightings made through a 9.65 mm wall, refined with the rig file's wall: one Gauss–Newton
    step in the wall (points eliminated) lands on the true wall from either side."""
    from dataclasses import replace
    from recon.rig_sensitivity import wall_thickness_check
    cell, cam, poses, P, I, J, uv0 = _scene(seed=12, n_points=300)
    uv = uv0 + np.random.default_rng(13).normal(0, 0.03, uv0.shape)
    rig_cell = replace(cell, wall_mm=rig_wall)
    O, D = _rays(cam, poses, I, uv)
    q, w, ok = trace_into_water(O, D, rig_cell, *NS)
    rt = ray_distance_triangulate(q, w, J, len(P))
    ref = refine_through_cell(rt.points, I, J, uv, cam, poses, rig_cell, NS)
    wc = wall_thickness_check(ref.points, I, J, uv, cam, poses, rig_cell, NS, ref.report["sigma_px_used"])
    print(f"\nrig wall {rig_wall}: fits {wc.wall_mm:.3f} ± {wc.sigma_mm:.3f} mm (true {cell.wall_mm})")
    assert wc.nominal_mm == rig_wall
    assert abs(wc.wall_mm - cell.wall_mm) < max(0.05, 4 * wc.sigma_mm) + 0.03 * abs(rig_wall - cell.wall_mm)
    assert 0 < wc.sigma_mm < 0.05


def test_refinement_with_the_cell_recovers_a_wrong_cell_radius():
    cell, cam, poses, P, I, J, uv0 = _scene(n_points=300)
    uv = uv0 + np.random.default_rng(9).normal(0, 0.05, uv0.shape)
    z_ref = float(cell.centre[2])
    p_true = cell.params(z_ref)
    p_wrong = p_true + np.array([0, 0, 2 * np.sqrt(cell.C) * 0.15, 0.05, -0.05, 0, 0])
    wrong = cell.with_params(p_wrong, z_ref)
    O, D = _rays(cam, poses, I, uv)
    q, w, _ = trace_into_water(O, D, wrong, *NS)
    rt = ray_distance_triangulate(q, w, J, len(P))
    fixed = refine_through_cell(rt.points, I, J, uv, cam, poses, wrong, NS)
    # a loose prior (the sticker fit would give ~µm): 0.5 mm in radius, 0.5 mm in centre
    sig = np.array([1e-4, 1e-2, 2 * np.sqrt(cell.C) * 0.5, 0.5, 0.5, 1e-3, 1e-3])
    joint = refine_through_cell(rt.points, I, J, uv, cam, poses, wrong, NS, fit_cell=True,
                                cell_prior=(p_wrong, np.diag(sig ** 2)), max_iterations=15)
    e_fixed = np.sqrt(np.nanmean(np.sum((fixed.points - P) ** 2, 1)))
    e_joint = np.sqrt(np.nanmean(np.sum((joint.points - P) ** 2, 1)))
    dr = np.sqrt(joint.cell.C) - np.sqrt(cell.C)
    print(f"\nwrong cell (+0.15 mm radius, 0.07 mm off centre): refined with it {e_fixed * 1e3:.1f} "
          f"µm RMS, {fixed.report['rms_px']:.3f} px; jointly with the cell {e_joint * 1e3:.1f} µm, "
          f"{joint.report['rms_px']:.3f} px; radius error {dr * 1e3:.1f} µm, centre error "
          f"{np.round((joint.cell.params(z_ref) - p_true)[3:5] * 1e3, 1)} µm")
    assert e_joint < 0.5 * e_fixed
    assert abs(dr) < 0.03


def test_refinement_of_2000_points_by_8_rays_converges():
    """The production size (speed is measured by tests/benchmarks/bench_recon.py, not here)."""
    cell = _cell()
    cam = _camera()
    poses = _ring_cameras(24, [650.0, 720.0], [30.0, 110.0])
    rng = np.random.default_rng(10)
    P = _membrane_points(2600, rng)
    I, J, uv0 = _sightings(P, poses, cam, cell, min_cos=0.5)
    # keep 8 sightings per point
    keep = np.zeros(len(J), bool)
    for p in range(len(P)):
        k = np.nonzero(J == p)[0]
        keep[k[:8]] = True
    I, J, uv0 = I[keep], J[keep], uv0[keep]
    used = np.unique(J)
    J = np.searchsorted(used, J)
    P = P[used]
    uv = uv0 + rng.normal(0, 0.1, uv0.shape)
    t0 = time.perf_counter()
    O, D = _rays(cam, poses, I, uv)
    q, w, _ = trace_into_water(O, D, cell, *NS)
    rt = ray_distance_triangulate(q, w, J, len(P))
    t1 = time.perf_counter()
    ref = refine_through_cell(rt.points, I, J, uv, cam, poses, cell, NS)
    t2 = time.perf_counter()
    print(f"\n{len(P)} points, {len(I)} sightings ({len(I) / len(P):.1f} per point): trace + "
          f"ray distance {t1 - t0:.3f} s, refinement {t2 - t1:.3f} s "
          f"({ref.report['iterations']} iterations)")
    assert np.isfinite(ref.points).all() and ref.report["converged"]


# ----------------------------------------------------------------------------------------------
# Rendered photos: the image against this forward model, and triangulation against the truth
# ----------------------------------------------------------------------------------------------
STATIONS_DS = [0, 1, 2, 3, 24, 25, 26, 27]
STATIONS_RENDER = [0, 1, 24, 25]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    if (DS / "truth.json").exists():
        truth = json.loads((DS / "truth.json").read_text())
        images = [im for im in truth["images"] if im["station"] in STATIONS_DS]
        return truth, DS, images
    from tests.fakes.render import render_photo_set
    from tests.fakes.world import default_world
    out = tmp_path_factory.mktemp("render_q")
    truth = json.loads(render_photo_set(default_world(), out, scale=0.25,
                                        stations=STATIONS_RENDER).read_text())
    return truth, out, truth["images"]


def _truth_cell(truth, paper_inner=False):
    c = truth["cell"]
    o = c["outer"]
    wall = np.sqrt(o["C"]) - np.sqrt(c["inner"]["C"])
    inner = None if paper_inner else tuple(c["inner"][k] for k in "ABC")
    return CellQuadric(o["A"], o["B"], o["C"], np.array(c["origin"]), np.array(c["R"]), wall,
                       inner_abc=inner), RefractiveIndices(c["n_air"], c["n_acrylic"],
                                                           c["n_water"])


def _measure_xcorners(truth, folder, images):
    """(image index, corner id, pixel) of X-corners found from each image alone."""
    from tests import fermat
    lay = truth["layout"]
    ch = lay["charuco"]
    geom = fermat.charuco_geometry(ch["squares_x"], ch["squares_y"], ch["square_mm"],
                                   ch["marker_mm"], ch["first_id"], lay["dictionary"])
    sheet = set(int(i) for i in geom.marker_ids)
    det = fermat.aruco_detector(lay["dictionary"])
    rows = []
    for k, im in enumerate(images):
        img = cv2.imread(str(Path(folder) / im["file"]), cv2.IMREAD_UNCHANGED)
        found = fermat.detect_markers(img, det)
        foreign = [c for i, c in found.items() if i not in sheet]  # cell stickers in front
        for cid, pred in fermat.predict_xcorners(geom, {i: c for i, c in found.items()
                                                        if i in sheet}).items():
            if pred.scale[0] / pred.scale[1] < 0.5:
                continue  # foreshortened
            reach = 0.7 * geom.square_mm * pred.scale[1]
            if any(cv2.pointPolygonTest((q.mean(0) + 1.4 * (q - q.mean(0))).astype(np.float32),
                                        (float(pred.uv[0]), float(pred.uv[1])), True) > -reach
                   for q in foreign):
                continue
            p = fermat.refine_xcorner_lines(img, geom, cid, pred)
            if np.all(np.isfinite(p)):
                rows.append((k, cid, p))
    return rows


@pytest.fixture(scope="module")
def measured(rendered):
    truth, folder, images = rendered
    rows = _measure_xcorners(truth, folder, images)
    cam = CameraModel(**truth["camera"])
    poses = [Pose(np.array(im["R"]), np.array(im["t"])) for im in images]
    I = np.array([r[0] for r in rows])
    cid = np.array([r[1] for r in rows])
    uv = np.array([r[2] for r in rows])
    ids = np.unique(cid)
    P = np.array([truth["targets"][f"corner:{i}"]["point"] for i in ids], float)
    return truth, cam, poses, I, np.searchsorted(ids, cid), uv, P


@pytest.mark.timeout(600)
def test_forward_model_lands_where_the_renderer_put_the_corners(measured):
    truth, cam, poses, I, J, uv, P = measured
    out = {}
    for name, paper in (("true inner wall", False), ("paper's Eq. 21 inner wall", True)):
        cell, ns = _truth_cell(truth, paper)
        pred = np.full_like(uv, np.nan)
        for i in np.unique(I):
            m = I == i
            pred[m] = project_points(P[J[m]], cam, poses[i], cell, ns)
        e = np.linalg.norm(pred - uv, axis=1)
        out[name] = e
        mean = np.nanmean(pred - uv, 0)
        print(f"\n{name}: {len(uv)} X-corners in {len(poses)} images, image − model: median "
              f"{np.median(e):.4f} p95 {np.percentile(e, 95):.4f} max {e.max():.4f} px; mean "
              f"offset ({mean[0]:+.4f}, {mean[1]:+.4f}) px")
    e = out["true inner wall"]
    assert len(e) >= 60 and np.all(np.isfinite(e))
    assert np.median(e) < 0.06 and np.percentile(e, 95) < 0.2


@pytest.mark.timeout(600)
def test_triangulating_measured_corners_with_true_poses_and_cell(measured):
    truth, cam, poses, I, J, uv, P = measured
    cell, ns = _truth_cell(truth)
    O, D = _rays(cam, poses, I, uv)
    q, w, _ = trace_into_water(O, D, cell, *ns)
    rt = ray_distance_triangulate(q, w, J, len(P))
    ref = refine_through_cell(rt.points, I, J, uv, cam, poses, cell, ns, huber_px=0.3)
    ok = np.isfinite(rt.points[:, 0])
    e_rd = np.linalg.norm(rt.points[ok] - P[ok], axis=1)
    e_rf = np.linalg.norm(ref.points[ok] - P[ok], axis=1)
    pred = np.sqrt(np.mean(np.sum(ref.sigma[ok] ** 2, 1)))
    print(f"\nmeasured X-corners, {len(poses)} images, {ok.sum()} of {len(P)} corners seen ≥ 3 "
          f"times ({np.mean(np.bincount(J)[ok]):.1f} rays each): 3D RMS error ray distance "
          f"{np.sqrt(np.mean(e_rd ** 2)) * 1e3:.1f} µm, refined {np.sqrt(np.mean(e_rf ** 2)) * 1e3:.1f}"
          f" µm (predicted {pred * 1e3:.1f} µm, posterior σ "
          f"{ref.report['sigma_px_posterior']:.3f} px); unresolved: "
          f"{sorted(set(r for r in ref.reason if r))}")
    assert ok.sum() >= 10  # 4 rendered views (CI) resolve ~13, the 8 stored ones ~47
    assert np.sqrt(np.mean(e_rf ** 2)) < 0.05
    assert all(ref.reason[p] for p in np.nonzero(~ok)[0])


@pytest.mark.parametrize("name, h", [("wall_mm", 0.1), ("n_acrylic", 0.002), ("n_water", 0.001)])
def test_point_shifts_per_rig_parameter_match_refitting_with_the_parameter_changed(name, h):
    """dX/dp from one linearisation (points eliminated) against the points refined again with
    the rig parameter actually changed: the shift the volume's rig σ is built from."""
    from dataclasses import replace
    from recon.rig_sensitivity import rig_sensitivities
    cell, cam, poses, P, I, J, uv0 = _scene(seed=21, n_points=150)
    uv = uv0 + np.random.default_rng(22).normal(0, 0.03, uv0.shape)
    O, D = _rays(cam, poses, I, uv)
    q, w, _ = trace_into_water(O, D, cell, *NS)
    rt = ray_distance_triangulate(q, w, J, len(P))
    ref = refine_through_cell(rt.points, I, J, uv, cam, poses, cell, NS)
    sens = rig_sensitivities(ref.points, I, J, uv, cam, poses, cell, NS, ref.report["sigma_px_used"])
    if name == "wall_mm":
        cell_h, ns_h = replace(cell, wall_mm=cell.wall_mm + h), NS
    else:
        cell_h, ns_h = cell, NS._replace(**{name: getattr(NS, name) + h})
    moved = refine_through_cell(ref.points, I, J, uv, cam, poses, cell_h, ns_h).points - ref.points
    predicted = h * sens.point_shift[name]
    ok = np.isfinite(moved).all(1)
    size = np.sqrt(np.mean(np.sum(moved[ok] ** 2, 1)))
    miss = np.sqrt(np.mean(np.sum((predicted[ok] - moved[ok]) ** 2, 1)))
    print(f"\n{name} + {h}: points move {1000 * size:.2f} µm RMS, linearised off by {1000 * miss:.3f} µm")
    assert size > 1e-3                        # the parameter matters at this step …
    assert miss < 0.03 * size                 # … and the linearisation gets its effect


def test_each_kind_of_target_gets_the_image_noise_of_its_own_sightings():
    """Two kinds of target seen through the cell with image noise 0.02 px (a sheet's X-corners)
    and 0.12 px (marker corners): one σ0 pooled over both gives the precise kind ~4× its σ; a σ0
    per group gives each kind its own noise and each point the scatter it has (over repeats), and
    leaves the points where they were (one weight per point: the estimate does not change)."""
    cell, cam, poses, P, I, J, uv0 = _scene(n_points=300)
    kind = (np.arange(len(P)) % 3 == 0).astype(int)          # 1: marker corners (a third)
    noise = np.where(kind == 1, 0.12, 0.02)
    rng = np.random.default_rng(11)
    O, D = _rays(cam, poses, I, uv0)
    q, w, _ = trace_into_water(O, D, cell, *NS)
    X0 = ray_distance_triangulate(q, w, J, len(P)).points
    errs, sig_g, sig_p = [], [], []
    for rep in range(4):
        uv = uv0 + rng.normal(0, 1, uv0.shape) * noise[J][:, None]
        pooled = refine_through_cell(X0, I, J, uv, cam, poses, cell, NS)
        grouped = refine_through_cell(X0, I, J, uv, cam, poses, cell, NS, groups=kind)
        np.testing.assert_allclose(grouped.points, pooled.points, atol=1e-12)
        by = grouped.report["sigma_px_by_group"]
        assert by[0] == pytest.approx(0.02, rel=0.1) and by[1] == pytest.approx(0.12, rel=0.1)
        assert np.all(grouped.sigma0_px == np.where(kind == 1, by[1], by[0]))
        errs.append(grouped.points - P)
        sig_g.append(grouped.sigma)
        sig_p.append(pooled.sigma)
    e, sg, sp = (np.concatenate(x) for x in (errs, sig_g, sig_p))
    k = np.tile(kind, 4)
    for label in (0, 1):
        m = k == label
        z_g = float(np.sqrt(np.mean((e[m] / sg[m]) ** 2)))
        z_p = float(np.sqrt(np.mean((e[m] / sp[m]) ** 2)))
        print(f"\nkind {label}: RMS(error/σ) {z_g:.2f} with its own σ0, {z_p:.2f} pooled")
        assert 0.85 < z_g < 1.15
    assert float(np.sqrt(np.mean((e[k == 0] / sp[k == 0]) ** 2))) < 0.4   # pooled: overstated


def test_grouped_covariance_with_the_cell_reduces_to_the_pooled_one_at_equal_noise():
    """With the cell fitted jointly, the grouped covariance weights each sighting by its group's
    σ0: at equal noise in both groups it must be the pooled covariance (to the groups' σ0
    estimates' ratio), and a group made noisier must widen its own points' σ, not the others'."""
    cell, cam, poses, P, I, J, uv0 = _scene(n_points=200)
    kind = (np.arange(len(P)) % 2).astype(int)
    rng = np.random.default_rng(5)
    O, D = _rays(cam, poses, I, uv0)
    q, w, _ = trace_into_water(O, D, cell, *NS)
    X0 = ray_distance_triangulate(q, w, J, len(P)).points
    uv = uv0 + rng.normal(0, 0.05, uv0.shape)
    pooled = refine_through_cell(X0, I, J, uv, cam, poses, cell, NS, fit_cell=True)
    grouped = refine_through_cell(X0, I, J, uv, cam, poses, cell, NS, fit_cell=True, groups=kind)
    by = grouped.report["sigma_px_by_group"]
    for label in (0, 1):
        m = kind == label
        ratio = grouped.sigma[m] / pooled.sigma[m]
        s_ratio = by[label] / pooled.report["sigma_px_used"]
        np.testing.assert_allclose(ratio, s_ratio, rtol=0.05)
    np.testing.assert_allclose(grouped.report["cell_sigma"], pooled.report["cell_sigma"], rtol=0.1)
    noisy = uv + rng.normal(0, 0.15, uv0.shape) * (kind[J] == 1)[:, None]
    g2 = refine_through_cell(X0, I, J, noisy, cam, poses, cell, NS, fit_cell=True, groups=kind)
    s0 = np.median(np.linalg.norm(g2.sigma[kind == 0], axis=1))
    s1 = np.median(np.linalg.norm(g2.sigma[kind == 1], axis=1))
    print(f"\nnoise 0.05 / 0.16 px: median σ {1e3 * s0:.2f} / {1e3 * s1:.2f} µm; σ0 by group "
          f"{g2.report['sigma_px_by_group']}")
    assert g2.report["sigma_px_by_group"][1] > 2.5 * g2.report["sigma_px_by_group"][0]
    assert s1 > 2.5 * s0
