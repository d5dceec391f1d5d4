"""The cell quadric (paper Eq. 7, 11–13, 21): its geometry, and the fit to points on the wall.

Synthetic tests build walls from closed forms here (not from the simulated world); the last tests
fit the true sticker corners and chord centres of a rendered set's truth file and print the
parameter errors (``pytest -s``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from recon.cell import (CellQuadric, fit_cell_quadric, sticker_centre_on_wall, sticker_sagitta,
                        tilt_rotation, wall_distance)
from recon.rig import CellNominal

DS = Path("/tmp/ds/charuco_q_d6/truth.json")


def _cell(A=-4.0e-4, B=3.0e-3, r=82.6, centre=(0.6, -0.4, 72.5), tilt=(-0.005, 0.0035),
          wall=9.65) -> CellQuadric:
    return CellQuadric(A, B, r * r, np.array(centre), tilt_rotation(*tilt), wall)


def _on_wall(cell: CellQuadric, theta, z_local):
    r = cell.outer().radius(z_local)
    return cell.to_global(np.column_stack([r * np.cos(theta), r * np.sin(theta), z_local]))


def _wrapped_stickers(cell: CellQuadric, theta, z_local, w):
    """Corners (N, 4, 3) of w × w stickers wrapped round the wall (arc w, axial w), and the
    crossing of their diagonals (the chord centre, as a triangulated diagonal centre is)."""
    corners = []
    for a, dz in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
        r = cell.outer().radius(z_local + dz * w / 2)
        corners.append(_on_wall(cell, theta + a * w / (2 * r), z_local + dz * w / 2))
    corners = np.stack(corners, axis=1)
    # the two diagonals are coplanar for a symmetric sticker: their midpoint-of-closest-approach
    p, q = corners[:, 0], corners[:, 2]
    s, t = corners[:, 1], corners[:, 3]
    centre = 0.25 * (p + q + s + t)  # symmetric rectangle: the diagonals bisect each other
    return corners, centre


def _sticker_layout(n_ring=48, rings=(-94.5, 87.5), strips=6, per_strip=14):
    th = [np.linspace(0, 2 * np.pi, n_ring, endpoint=False)] * len(rings)
    z = [np.full(n_ring, zr) for zr in rings]
    for k in range(strips):
        th.append(np.full(per_strip, 2 * np.pi * k / strips + 0.06))
        z.append(np.linspace(-100, 95, per_strip))
    return np.concatenate(th), np.concatenate(z)


def test_inner_wall_is_the_papers_eq21_unless_given():
    cell = _cell()
    inner = cell.inner()
    assert (inner.A, inner.B) == (cell.A, cell.B)
    assert inner.C == pytest.approx((np.sqrt(cell.C) - cell.wall_mm) ** 2, rel=1e-15)
    given = CellQuadric(cell.A, cell.B, cell.C, cell.centre, cell.R, cell.wall_mm,
                        inner_abc=(-3.9e-4, 3.0e-3, 73.0 ** 2))
    assert given.inner().radius(0.0) == pytest.approx(73.0)


def test_recentring_keeps_the_surface_and_flipping_the_axis_reverses_b():
    cell = _cell()
    X = _on_wall(cell, np.linspace(0, 6, 40), np.linspace(-140, 140, 40))
    for z_ref in (0.0, 150.0):
        c2 = cell.recentred(z_ref)
        assert c2.centre[2] == pytest.approx(z_ref)
        assert np.max(np.abs(wall_distance(X, c2))) < 1e-9
    flipped = CellQuadric(cell.A, -cell.B, cell.C, cell.centre,
                          cell.R @ np.diag([1.0, -1.0, -1.0]), cell.wall_mm)
    assert np.max(np.abs(wall_distance(X, flipped))) < 1e-9
    assert np.allclose(flipped.recentred(10.0).params(), cell.recentred(10.0).params())
    # radius profile at global heights: the axis point at that height
    z = np.array([-50.0, 72.5, 200.0])
    zl = cell.axial_of_height(z)
    assert np.allclose(cell.to_global(np.column_stack([0 * zl, 0 * zl, zl]))[:, 2], z)
    assert np.allclose(cell.radius_profile(z), np.sqrt(cell.A * zl ** 2 + cell.B * zl + cell.C))


def test_fit_recovers_a_tilted_barrel_from_points_on_the_wall():
    truth = _cell()
    th, z = _sticker_layout()
    rng = np.random.default_rng(5)
    X = _on_wall(truth, th, z)
    cell, res, rep = fit_cell_quadric(X, CellNominal())
    err = np.array(rep["params"]) - truth.recentred(rep["z_ref_mm"]).params()
    assert np.max(np.abs(res)) < 1e-8
    assert np.all(np.abs(err) < 1e-8 * np.array([1e-3, 1e-1, 1e3, 1, 1, 1e-2, 1e-2]))
    assert cell.tilt_deg == pytest.approx(truth.tilt_deg, abs=1e-9)
    # noisy points: errors within 3 reported standard uncertainties
    Xn = X + rng.normal(0, 0.02, X.shape)
    cell, res, rep = fit_cell_quadric(Xn, CellNominal())
    err = np.array(rep["params"]) - truth.recentred(rep["z_ref_mm"]).params()
    z_g = np.linspace(-25, 165, 7)  # the stickers' height range
    r_err = cell.radius_profile(z_g) - truth.radius_profile(z_g)
    print(f"\nfit to {len(X)} points with 0.02 mm noise: RMS {rep['rms_mm']:.4f} mm, "
          f"|err|/sigma {np.round(np.abs(err) / rep['param_sigma'], 2)}, radius errors "
          f"{np.round(r_err * 1e3, 1)} µm, tilt {rep['tilt_deg']:.4f}° (true {truth.tilt_deg:.4f}°)")
    assert rep["rms_mm"] == pytest.approx(0.02, rel=0.25)  # 3D noise, ~1D across the wall
    assert np.all(np.abs(err) < 3.5 * np.array(rep["param_sigma"]))
    assert np.max(np.abs(r_err)) < 0.01


def test_fit_ignores_a_few_gross_outliers():
    truth = _cell()
    th, z = _sticker_layout()
    X = _on_wall(truth, th, z)
    X[::25] += np.array([1.5, -1.0, 0.5])  # mis-identified stickers
    cell, res, rep = fit_cell_quadric(X, CellNominal())
    z_g = np.linspace(-80, 225, 7)
    assert np.max(np.abs(cell.radius_profile(z_g) - truth.radius_profile(z_g))) < 1e-6
    assert rep["n_outliers"] == len(X[::25])


def test_sticker_centres_sit_a_sagitta_inside_the_wall_and_are_corrected():
    truth = _cell()
    th, z = _sticker_layout()
    w = 7.0
    corners, centres = _wrapped_stickers(truth, th, z, w)
    r = np.sqrt(truth.C)
    inside = -wall_distance(centres, truth)
    assert np.allclose(inside, w * w / (8 * r), rtol=0.01)  # ≈ 0.074 mm
    rho = truth.outer().radius(truth.to_local(centres)[:, 2])
    assert np.allclose(inside, sticker_sagitta(rho, w, truth.A,
                                               (2 * truth.A * truth.to_local(centres)[:, 2]
                                                + truth.B) / (2 * rho)), atol=2e-6)
    moved = sticker_centre_on_wall(centres, truth, w)
    assert np.max(np.abs(wall_distance(moved, truth))) < 2e-6
    # fitting the chord centres as if on the wall reads the radius low by the sagitta;
    # modelling it (marker_mm) removes the bias; corners need no correction
    z_g = np.linspace(-80, 225, 7)
    for pts, mm, bias, tol in ((centres, None, -w * w / (8 * r), 1e-4), (centres, w, 0.0, 2e-6),
                               (corners.reshape(-1, 3), None, 0.0, 2e-6)):
        cell, _, _ = fit_cell_quadric(pts, CellNominal(), marker_mm=mm)
        assert np.allclose(cell.radius_profile(z_g) - truth.radius_profile(z_g), bias,
                           atol=tol)


def test_fit_says_what_is_wrong_with_too_few_points():
    with pytest.raises(ValueError, match="need at least 12"):
        fit_cell_quadric(np.zeros((5, 3)), CellNominal())


# ----------------------------------------------------------------------------------------------
# The rendered set's truth: true sticker corners and chord centres
# ----------------------------------------------------------------------------------------------
def _truth():
    if not DS.exists():
        pytest.skip(f"{DS} not present (rendered test data)")
    t = json.loads(DS.read_text())
    c = t["cell"]
    cell = CellQuadric(c["outer"]["A"], c["outer"]["B"], c["outer"]["C"], np.array(c["origin"]),
                       np.array(c["R"]), np.sqrt(c["outer"]["C"]) - np.sqrt(c["inner"]["C"]),
                       inner_abc=tuple(c["inner"][k] for k in "ABC"))
    stickers = [v for v in t["targets"].values() if v["group"] == "cell"]
    return t, cell, stickers


def test_fit_on_the_true_sticker_corners_of_a_rendered_set():
    t, truth, stickers = _truth()
    corners = np.array([s["corners"] for s in stickers], float)
    nominal = CellNominal()
    z_g = np.linspace(*nominal.z_range_mm, 7)
    out = {}
    for name, pts, mm in (("corners", corners.reshape(-1, 3), None),
                          ("diagonal centres, sagitta modelled", corners.mean(1), 7.0),
                          ("diagonal centres as if on the wall", corners.mean(1), None)):
        cell, res, rep = fit_cell_quadric(pts, nominal, marker_mm=mm)
        err = np.array(rep["params"]) - truth.recentred(rep["z_ref_mm"]).params()
        r_err = cell.radius_profile(z_g) - truth.radius_profile(z_g)
        out[name] = r_err
        print(f"\n{name} ({len(pts)} points): RMS {rep['rms_mm']:.2e} mm; errors A {err[0]:.1e}, "
              f"B {err[1]:.1e}, C {err[2]:.2e} mm², centre ({err[3]:.1e}, {err[4]:.1e}) mm, "
              f"tilt ({err[5]:.1e}, {err[6]:.1e}) rad; radius error over the tube "
              f"{np.abs(r_err).max() * 1e3:.3f} µm max; tilt {rep['tilt_deg']:.4f}° "
              f"(true {truth.tilt_deg:.4f}°)")
    assert np.abs(out["corners"]).max() < 1e-6
    assert np.abs(out["diagonal centres, sagitta modelled"]).max() < 2e-3
    assert out["diagonal centres as if on the wall"].mean() == pytest.approx(-0.074, abs=0.005)
    # the world's inner wall is not the paper's Eq. 21 (a real tube thins under pressure)
    eq21 = CellQuadric(truth.A, truth.B, truth.C, truth.centre, truth.R, truth.wall_mm)
    d = eq21.radius_profile(z_g, "inner") - truth.radius_profile(z_g, "inner")
    print(f"paper's inner wall (Eq. 21) vs the true inner wall: {np.round(d * 1e3, 2)} µm")
    assert np.abs(d).max() < 0.02
