"""Bundle adjustment (recon/bundle.py) as a specification, checked against the simulated truth.

The detections here are made from the world's truth: the true 3D corners projected with the
true poses and camera (cv2.projectPoints, an independent projector), with Gaussian noise, keeping
markers that face the camera, are not hidden by a post, and whose line of sight stays clear of
the true (tilted, offset, barrel-shaped) cell — tested by sampling the sight line against the
true quadric, not by the product's own test. "Refracted" detections (control markers seen
through the cell, far-side stickers) are added displaced, as the cell would displace them: the
adjustment must exclude them. Nothing here needs /tmp data; the rendered sets are used by
``test_rendered_set_*`` when they exist.
"""
from __future__ import annotations

import json
import time
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.bundle import BundleResult, adjust, nominal_cell_crossing
from recon.camera import CameraModel, Pose
from recon.observations import ImageDetections
from recon.rig import CellNominal
from recon.targets import TargetLayout

NOISE_PX = 0.05
COS_MAX_VIEW = np.cos(np.deg2rad(75.0))


# ---- truth, independent of the product --------------------------------------------------
@lru_cache(maxsize=2)
def _world_truth(layout_style: str = "charuco"):
    from tests.fakes.truth import target_truth
    from tests.fakes.world import default_world
    world = default_world(layout=layout_style)
    cam = world.camera_model().scaled(0.25)
    poses = [world.camera_pose(st.camera, st.azimuth_deg) for st in world.stations]
    return world, cam, poses, target_truth(world), world.cell_geometry()


def _inside_cell(cell, pts):
    loc = cell.to_local(pts)
    r2 = loc[..., 0] ** 2 + loc[..., 1] ** 2
    q = cell.outer
    return (r2 < q.A * loc[..., 2] ** 2 + q.B * loc[..., 2] + q.C) & (loc[..., 2] > cell.z_min) \
        & (loc[..., 2] < cell.z_max)


def _inside_posts(layout, pts):
    hit = np.zeros(pts.shape[:-1], bool)
    for post in layout.control:
        a = np.deg2rad(post.rotation_deg)
        d = pts[..., :2] - np.array(post.centre_mm)
        u = d[..., 0] * np.cos(a) + d[..., 1] * np.sin(a)
        v = -d[..., 0] * np.sin(a) + d[..., 1] * np.cos(a)
        hit |= (np.abs(u) < post.width_mm / 2 - 1e-6) & (np.abs(v) < post.width_mm / 2 - 1e-6)
    return hit


def _sight_samples(C, P, t_end=0.995, n=300):
    s = np.linspace(0.0, t_end, n)
    return C + s[:, None, None] * (P[None] - C)          # (n, N, 3)


def synthetic_detections(layout, cam, poses, targets, cell, noise_px=NOISE_PX, seed=0,
                         refracted_shift_px=0.0, drop_control=()):
    """ImageDetections per pose from the truth, as described in the module docstring."""
    rng = np.random.default_rng(seed)
    control = layout.control_markers()
    keys = [k for k, v in targets.items() if k.startswith("marker:") and v["medium"] == "air"]
    ids = np.array([int(k.split(":")[1]) for k in keys])
    centres = np.array([targets[k]["centre"] for k in keys])
    corners = np.array([targets[k]["corners"] for k in keys])
    is_ctrl = np.array([targets[k]["group"] == "control" for k in keys])
    normals = np.zeros_like(centres)
    normals[is_ctrl] = [control[i]["normal"] for i in ids[is_ctrl]]
    loc = cell.to_local(centres[~is_ctrl])
    n_loc = np.column_stack([2 * loc[:, 0], 2 * loc[:, 1], -(2 * cell.outer.A * loc[:, 2] + cell.outer.B)])
    n_glob = n_loc @ cell.R.T
    normals[~is_ctrl] = n_glob / np.linalg.norm(n_glob, axis=1, keepdims=True)
    out = []
    for i, pose in enumerate(poses):
        C = pose.centre
        view = C - centres
        facing = np.einsum("ij,ij->i", view, normals) / np.linalg.norm(view, axis=1)
        samples = _sight_samples(C, centres)
        through_cell = _inside_cell(cell, samples).any(axis=0)
        hidden = _inside_posts(layout, samples).any(axis=0)
        rvec = cv2.Rodrigues(pose.R)[0]
        uv = cv2.projectPoints(corners.reshape(-1, 3), rvec, pose.t, cam.K, cam.dist)[0].reshape(-1, 4, 2)
        in_frame = ((uv > 5).all(axis=(1, 2)) & (uv[..., 0] < cam.width - 5).all(axis=1)
                    & (uv[..., 1] < cam.height - 5).all(axis=1))
        keep = (facing > COS_MAX_VIEW) & ~hidden & in_frame & ~through_cell
        if i in drop_control:
            keep &= ~is_ctrl
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        if refracted_shift_px:
            # seen through the cell: control markers behind it, stickers from behind (far side)
            seen_through = in_frame & ~hidden & through_cell & np.where(is_ctrl, facing > COS_MAX_VIEW,
                                                                        facing < -COS_MAX_VIEW)
            shift = rng.uniform(0.3, 1.0, (len(keys), 1, 1)) * refracted_shift_px * np.array([1.0, 0.3])
            uv = np.where(seen_through[:, None, None], uv + shift, uv)
            keep |= seen_through
        out.append(ImageDetections(image_index=i, width=cam.width, height=cam.height,
                                   marker_ids=ids[keep], marker_corners=uv[keep],
                                   marker_centres=uv[keep].mean(axis=1)))
    return out


def nominal_cell() -> CellNominal:
    return CellNominal()   # the rig file's nominal cell: axis at (0, 0), outer radius 82.55 mm


def pose_errors(result: BundleResult, poses):
    dc, da = [], []
    for p, q in zip(result.poses, poses):
        if p is None:
            continue
        dc.append(np.linalg.norm(p.centre - q.centre))
        dR = p.R @ q.R.T
        da.append(np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return np.array(dc), np.array(da)


def tie_errors(result: BundleResult, targets, centres=False):
    err, sig = [], []
    for key, x in result.tie_points.items():
        parts = key.split(":")
        if len(parts) == 3 and not centres:
            truth = np.array(targets[f"marker:{parts[1]}"]["corners"][int(parts[2])])
        elif len(parts) == 2 and centres:
            truth = np.array(targets[key]["corners"]).mean(axis=0)   # the chord-plane centre
        else:
            continue
        err.append(x - truth)
        sig.append(result.tie_sigma[key])
    return np.array(err), np.array(sig)


# ---- specifications -----------------------------------------------------------------------
def test_nominal_crossing_test_separates_near_and_far_side_of_the_cell():
    cell = CellNominal(outer_radius_mm=80.0, axis_xy_mm=(1.0, -2.0), z_range_mm=(-100.0, 200.0))
    crosses = nominal_cell_crossing(cell, margin_mm=2.0)
    C = np.array([700.0, 0.0, 50.0])
    # the limb seen from 699 mm off the axis is at acos(80 / 699) = 83.4° from the camera's side
    th = np.deg2rad([0.0, 60.0, 82.0, 85.0, 120.0, 180.0, -100.0])
    wall = np.column_stack([1 + 80 * np.cos(th), -2 + 80 * np.sin(th), np.full(7, 50.0)])
    assert crosses(C, wall).tolist() == [False, False, False, True, True, True, True]
    posts = np.array([[0.0, 125.0, 40.0], [0.0, -125.0, 40.0], [-150.0, 0.0, 40.0],
                      [-150.0, 0.0, 260.0], [300.0, 0.0, 40.0]])
    # beside the cell: clear; straight behind it: crosses; behind but above the tube: clear
    assert crosses(C, posts).tolist() == [False, False, True, False, False]
    # from above the tube: straight down the axis is through the cell; staying above it is not
    assert crosses(np.array([1.0, -2.0, 400.0]), np.array([[1.0, -2.0, -150.0], [1.0, 150.0, 300.0]])).tolist() \
        == [True, False]


@pytest.fixture(scope="module")
def synthetic_run():
    world, cam, poses, targets, cell = _world_truth()
    dets = synthetic_detections(world.layout, cam, poses, targets, cell, refracted_shift_px=15.0)
    t0 = time.perf_counter()
    res = adjust(cam, dets, world.layout, nominal_cell())
    return res, time.perf_counter() - t0, poses, targets, dets


def test_poses_and_tie_points_match_the_truth(synthetic_run):
    res, seconds, poses, targets, _ = synthetic_run
    assert not res.dropped and all(p is not None for p in res.poses)
    dc, da = pose_errors(res, poses)
    err, sig = tie_errors(res, targets)
    print(f"\n48 images, {res.n_observations} obs, {seconds:.2f} s: centre error max {dc.max():.3f} mm, "
          f"rotation max {da.max() * 3600:.1f}\"; tie corners {len(err)}, 3D RMS "
          f"{np.sqrt((err ** 2).sum(1).mean()):.4f} mm; rms {res.rms_px:.3f} px")
    assert dc.max() < 0.2 and da.max() < 0.01
    assert len(err) > 400
    assert np.sqrt((err ** 2).sum(axis=1).mean()) < 0.01
    # 0.05 px noise per coordinate → RMS of a 2D residual ≈ 0.07 px
    assert 0.04 < res.rms_px < 0.09
    assert max(res.image_rms_px.values()) < 0.12


def test_refracted_observations_are_excluded(synthetic_run):
    res, _, poses, targets, dets = synthetic_run
    # the injected through-the-cell detections are many px off: all excluded, none survive as
    # outliers, and the fit stays at the noise level
    assert res.excluded_refracted > 100
    assert res.rms_px < 0.09


def test_uncertainties_agree_with_the_observed_errors(synthetic_run):
    res, _, poses, targets, _ = synthetic_run
    err, sig = tie_errors(res, targets)
    z = err / sig
    ratio = np.sqrt((z ** 2).mean())
    assert 0.5 < ratio < 2.0, ratio
    errc, sigc = tie_errors(res, targets, centres=True)
    assert len(errc) > 100
    assert 0.5 < np.sqrt(((errc / sigc) ** 2).mean()) < 2.0
    dc, _ = pose_errors(res, poses)
    sc = np.array([np.linalg.norm(res.pose_sigma[i][:3]) for i in range(len(poses))])
    assert 0.5 < np.sqrt((dc ** 2).mean() / (sc ** 2).mean()) < 2.0


def test_a_given_cell_surface_replaces_the_nominal_test():
    world, cam, poses, targets, cell = _world_truth()
    sub = list(range(0, 48, 4))
    dets = synthetic_detections(world.layout, cam, [poses[i] for i in sub], targets, cell, seed=7,
                                refracted_shift_px=15.0)

    def true_cell(centre, points):     # the pipeline's fitted cell would do this; here: the truth
        return _inside_cell(cell, _sight_samples(centre, np.asarray(points))).any(axis=0)

    res = adjust(cam, dets, world.layout, nominal_cell(), cell_surface=true_cell)
    assert res.excluded_refracted > 50 and res.rms_px < 0.09 and not res.dropped
    calls = []

    def nothing_crosses(centre, points):
        calls.append(len(points))
        return np.zeros(len(points), bool)

    # a surface that lets everything through lets the displaced detections in: named, not silent
    res = adjust(cam, dets, world.layout, nominal_cell(), cell_surface=nothing_crosses)
    assert calls and res.excluded_refracted == 0
    assert res.rms_px > 0.5 and any(w.startswith(("high_rms", "outliers")) for w in res.warnings)


def test_markers_in_water_are_not_used():
    world, cam, poses, targets, cell = _world_truth()
    sub = list(range(0, 48, 4))
    dets = synthetic_detections(world.layout, cam, [poses[i] for i in sub], targets, cell, seed=8)
    base = adjust(cam, dets, world.layout, nominal_cell())
    rng = np.random.default_rng(1)
    L = world.layout
    water = np.array([L.membrane.ids[0], L.membrane.ids[5], L.pedestal.ids[0], L.cap.ids[3], 999])
    more = []
    for d in dets:
        junk = rng.uniform(100, 1000, (len(water), 4, 2))
        more.append(ImageDetections(d.image_index, d.width, d.height,
                                    np.concatenate([d.marker_ids, water]),
                                    np.concatenate([d.marker_corners, junk]),
                                    np.concatenate([d.marker_centres, junk.mean(axis=1)])))
    res = adjust(cam, more, world.layout, nominal_cell())
    assert res.n_observations == base.n_observations
    assert res.tie_points.keys() == base.tie_points.keys()
    assert not any(w.startswith("outliers") for w in res.warnings)


def test_image_without_control_is_resected_on_the_stickers():
    world, cam, poses, targets, cell = _world_truth()
    sub = list(range(0, 48, 4))
    dets = synthetic_detections(world.layout, cam, [poses[i] for i in sub], targets, cell,
                                seed=3, drop_control=(2,))
    res = adjust(cam, dets, world.layout, nominal_cell())
    assert res.poses[2] is not None and not res.dropped
    assert any(w.startswith("resected: image 2") for w in res.warnings)
    dc, da = pose_errors(res, [poses[i] for i in sub])
    assert dc.max() < 0.3


def test_bad_input_is_named():
    world, cam, poses, targets, cell = _world_truth()
    dets = synthetic_detections(world.layout, cam, poses[:4], targets, cell)
    with pytest.raises(ValueError, match="at least 2"):
        adjust(cam, dets[:1], world.layout, nominal_cell())
    with pytest.raises(ValueError, match="camera model"):
        adjust(cam.scaled(0.5), dets, world.layout, nominal_cell())
    with pytest.raises(ValueError, match="loss"):
        adjust(cam, dets, world.layout, nominal_cell(), loss="l3")
    no_control = synthetic_detections(world.layout, cam, poses[:4], targets, cell,
                                      drop_control=range(4))
    with pytest.raises(ValueError, match="control markers"):
        adjust(cam, no_control, world.layout, nominal_cell())
    # one image without control or enough stickers: dropped with a reason, not invented
    dets2 = list(dets)
    d = dets2[3]
    dets2[3] = ImageDetections(3, d.width, d.height, d.marker_ids[:2], d.marker_corners[:2],
                               d.marker_centres[:2])
    res = adjust(cam, dets2, world.layout, nominal_cell())
    assert res.poses[3] is None and "too few control points" in res.dropped[3]


def test_a_wrong_marker_identity_is_rejected_not_absorbed():
    world, cam, poses, targets, cell = _world_truth()
    sub = list(range(0, 48, 3))
    dets = synthetic_detections(world.layout, cam, [poses[i] for i in sub], targets, cell, seed=5)
    d = dets[0]
    ctrl = np.flatnonzero(d.marker_ids >= 600)
    ids = d.marker_ids.copy()
    ids[ctrl[0]], ids[ctrl[1]] = ids[ctrl[1]], ids[ctrl[0]]     # two control markers swapped
    dets[0] = ImageDetections(0, d.width, d.height, ids, d.marker_corners, d.marker_centres)
    res = adjust(cam, dets, world.layout, nominal_cell())
    dc, _ = pose_errors(res, [poses[i] for i in sub])
    assert dc.max() < 0.3
    assert res.image_rms_px[0] < 0.12
    assert any(w.startswith("outliers:") for w in res.warnings)


# ---- rendered sets (skipped without /tmp/ds) ----------------------------------------------
DS = Path("/tmp/ds")


def _load_set(name):
    path = DS / name / "truth.json"
    if not path.exists():
        pytest.skip(f"{path} not rendered")
    truth = json.loads(path.read_text())
    cam = CameraModel(**truth["camera"])
    poses = [Pose(R=np.array(im["R"]), t=np.array(im["t"])) for im in truth["images"]]
    return truth, cam, poses


@pytest.mark.parametrize("name", ["charuco_q_d6"])
def test_rendered_set_detections(name):
    """On the rendered photos with the product's own detector (when it exists)."""
    detect = pytest.importorskip("recon.detect")
    truth, cam, poses = _load_set(name)
    layout = TargetLayout(membrane_style=truth["layout"]["membrane_style"])
    dets = [detect.detect_image(cv2.imread(str(DS / name / im["file"]), cv2.IMREAD_GRAYSCALE),
                                layout, k) for k, im in enumerate(truth["images"])]
    res = adjust(cam, dets, layout, nominal_cell())
    dc, da = pose_errors(res, poses)
    err, sig = tie_errors(res, truth["targets"])
    print(f"\n{name}: centre err RMS {np.sqrt((dc ** 2).mean()):.3f} mm, rot RMS {np.sqrt((da ** 2).mean()):.4f}°, "
          f"tie 3D RMS {np.sqrt((err ** 2).sum(1).mean()):.4f} mm, rms {res.rms_px:.3f} px, "
          f"err/σ {np.sqrt(((err / sig) ** 2).mean()):.2f}")
    # quarter resolution: 0.023 mm / 8" poses and 0.029 mm tie corners measured (half: 0.008 mm,
    # 2.6", 0.0034 mm)
    assert len(res.dropped) == 0 and len(err) > 600
    assert np.sqrt((dc ** 2).mean()) < 0.05 and np.sqrt((da ** 2).mean()) < 20 / 3600
    assert np.sqrt((err ** 2).sum(1).mean()) < 0.04
    assert 0.5 < np.sqrt(((err / sig) ** 2).mean()) < 2.0
