"""The volume's response to shared shifts of the points, and the detector-bias bound: what the
volume's rig and detector σ are built from (recon/pipeline.py)."""
from __future__ import annotations

import numpy as np
import pytest

from recon.surface import fit_surface
from recon.uncertainty import detection_bias_shift
from tests.fakes.world import sheared_world
from tests.fakes.truth import photo_set_truth


def _truth_points(world):
    t = photo_set_truth(world, [], 0.5)
    pts = {}
    for key, v in t["targets"].items():
        if v["medium"] != "water":
            continue
        if "corners" in v:
            pts.update({f"{key}:{k}": np.array(c) for k, c in enumerate(v["corners"])})
        else:
            pts[key] = np.array(v["point"])
    return pts, world.layout, t


@pytest.mark.parametrize("style", ["aruco", "charuco"])
def test_the_linear_volume_change_matches_a_refit(style):
    world = sheared_world(style, 6.0)
    pts, layout, _ = _truth_points(world)
    from recon.rig import SpecimenNominal
    spec = SpecimenNominal()
    model, res = fit_surface(pts, layout, spec, use_membrane_markers=False, jackknife_folds=0)
    rng = np.random.default_rng(3)
    ring_ids = {f"marker:{i}" for i in (*layout.pedestal.ids, *layout.cap.ids)}
    for what in ("radial", "random", "pedestal up"):
        shift = {}
        for k, p in pts.items():
            base = k.rsplit(":", 1)[0] if k.count(":") == 2 else k
            if what == "pedestal up":
                if base in {f"marker:{i}" for i in layout.pedestal.ids}:
                    shift[k] = 0.01 * model.axis_dir
                continue
            if base in ring_ids:
                continue
            rel = p - model.axis_point
            rad = rel - (rel @ model.axis_dir) * model.axis_dir
            rad /= np.linalg.norm(rad)
            amp = 0.002 if what == "radial" else rng.normal(0, 0.004)
            shift[k] = amp * rad
        moved = {k: p + shift.get(k, 0.0) for k, p in pts.items()}
        _, res_m = fit_surface(moved, layout, spec, use_membrane_markers=False, jackknife_folds=0)
        refit = res_m.soil_volume_mm3 - res.soil_volume_mm3
        linear = res.volume_change(shift)
        print(f"\n{style} {what}: refit {refit:+.3f} mm³, linear {linear:+.3f} mm³")
        assert abs(refit) > 0.5
        assert linear == pytest.approx(refit, rel=0.08)


def test_the_detector_bias_bound_is_the_worst_image_bias():
    """For a point seen n times with Jacobian J (2 px per mm and sighting), the largest shift
    along d that image biases of ``b`` px per sighting can make is what the bound gives, and no
    bias of that size makes more."""
    rng = np.random.default_rng(5)
    n = 9
    J = rng.normal(0, 10.0, (2 * n, 3))
    H = J.T @ J
    s0 = 0.05
    cov = s0 ** 2 * np.linalg.inv(H)
    d = np.array([0.6, 0.8, 0.0])
    b = 0.007
    bound = detection_bias_shift(cov[None], np.array([n]), s0, d[None], b)[0] @ d
    # the worst bias: v ∝ J H⁻¹ d, each sighting's 2-vector scaled to length b
    dirs = (J @ np.linalg.solve(H, d)).reshape(n, 2)
    worst = np.zeros(0)
    v_eq = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * b).ravel()
    reach_eq = d @ np.linalg.solve(H, J.T @ v_eq)
    for _ in range(2000):
        v = rng.normal(size=(n, 2))
        v = (v / np.linalg.norm(v, axis=1, keepdims=True) * b).ravel()
        worst = np.append(worst, abs(d @ np.linalg.solve(H, J.T @ v)))
    assert bound > 0
    assert worst.max() <= bound * (1 + 1e-9)
    assert abs(reach_eq) <= bound * (1 + 1e-9)
    assert abs(reach_eq) > 0.5 * bound          # a consistent bias gets near the bound
