"""recon.surface: soil volume and sections from 3D membrane target points.

Checked against closed forms (an analytic barrel sampled at other layouts than the default),
against the simulated world's exact target points (tests.fakes.truth.target_truth), and, when
the rendered sets are present, against their truth.json.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from recon.rig import SpecimenNominal
from recon.surface import fit_surface, marker_centre_to_surface, soil_mesh
from recon.targets import ArucoGrid, CharucoSheet, MarkerRing, TargetLayout

R, H, A, E = 35.5, 140.0, 3.0, 0.1     # barrel: r(θ, z) = R + A sin²(πz/H)(1 + E cos 2θ)


def barrel_radius(theta, z):
    return R + A * np.sin(np.pi * z / H) ** 2 * (1 + E * np.cos(2 * theta))


def barrel_volume() -> float:
    """∫∫ r²/2 dθ dz with ∫sin² = H/2, ∫sin⁴ = 3H/8, ∫(1 + E cos 2θ)² dθ = 2π(1 + E²/2)."""
    return np.pi * H * (R * R + R * A + 3.0 / 8.0 * A * A * (1 + E * E / 2))


def barrel_section_area(z):
    s2 = np.sin(np.pi * z / H) ** 2
    return np.pi * (R * R + 2 * R * A * s2 + A * A * s2 * s2 * (1 + E * E / 2))


def rotation(ax_deg: float, ay_deg: float) -> np.ndarray:
    ax, ay = np.deg2rad([ax_deg, ay_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


ROT, SHIFT = rotation(0.4, -0.3), np.array([1.2, -0.7, 0.05])   # a tilted, offset specimen


def place(theta, z, radius):
    """Specimen-frame cylindrical (θ, z, ρ) → global points, N × 3."""
    p = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.asarray(z, float) + 0 * theta], -1)
    return p @ ROT.T + SHIFT


def diagonals_centre(corners: np.ndarray) -> np.ndarray:
    """What a detector measures: the closest point of the quad's two diagonals (0–2, 1–3)."""
    p, u = corners[0], corners[2] - corners[0]
    q, v = corners[1], corners[3] - corners[1]
    w = p - q
    a, b, c, d, e = u @ u, u @ v, v @ v, u @ w, v @ w
    den = a * c - b * b
    return 0.5 * (p + (b * e - c * d) / den * u + q + (a * e - b * d) / den * v)


def marker_on_barrel(theta, z, half):
    """A square marker of half size ``half`` bent onto the barrel: its diagonals' centre."""
    th = theta + np.array([-1, 1, 1, -1]) * half / R       # printed on the unstretched radius R
    zz = z + np.array([1, 1, -1, -1]) * half
    return diagonals_centre(place(th, zz, barrel_radius(th, zz)))


def ring_points(ring: MarkerRing, z_face: float, sign: float, chord: bool) -> dict:
    """Markers on a platen of radius R, ``offset_mm`` below (sign −1) / above (+1) its face."""
    out = {}
    h = ring.marker_mm / 2
    for k, i in enumerate(ring.ids):
        th = np.deg2rad(ring.theta0_deg) + 2 * np.pi * k / ring.count
        z = z_face + sign * ring.offset_mm
        if chord:
            ths = th + np.array([-1, 1, 1, -1]) * h / R
            zs = z + np.array([1, 1, -1, -1]) * h
            out[f"marker:{i}"] = diagonals_centre(place(ths, zs, np.full(4, R)))
        else:
            out[f"marker:{i}"] = place(np.array(th), z, R)
    return out


ARUCO = TargetLayout(membrane_style="aruco",
                     membrane_aruco=ArucoGrid(rings=9, columns=12, marker_mm=5.0, first_id=0,
                                              z_first_mm=10.0, z_last_mm=130.0, theta0_deg=10.0),
                     pedestal=MarkerRing(count=10, marker_mm=5.0, first_id=200, offset_mm=9.0),
                     cap=MarkerRing(count=12, marker_mm=5.0, first_id=220, offset_mm=15.0,
                                    theta0_deg=7.0))
SQ = 2 * np.pi * R / 20
CHARUCO = TargetLayout(membrane_style="charuco",
                       membrane_charuco=CharucoSheet(squares_x=20, squares_y=12, square_mm=SQ,
                                                     marker_mm=0.7 * SQ, z_bottom_mm=3.1,
                                                     seam_deg=37.0),
                       pedestal=ARUCO.pedestal, cap=ARUCO.cap)
NO_MEMBRANE = SpecimenNominal(diameter_mm=2 * R, height_mm=H, membrane_mm=0.0)


def barrel_points(layout: TargetLayout, chord: bool = True) -> dict:
    pts = {}
    if layout.membrane_style == "aruco":
        g = layout.membrane_aruco
        for r, z in enumerate(g.ring_heights_mm()):
            for c in range(g.columns):
                th = np.deg2rad(g.theta0_deg) + 2 * np.pi * c / g.columns
                key = f"marker:{g.first_id + r * g.columns + c}"
                pts[key] = (marker_on_barrel(th, z, g.marker_mm / 2) if chord
                            else place(np.array(th), z, barrel_radius(th, z)))
    else:
        cs = layout.membrane_charuco
        nx = cs.squares_x - 1
        for j in range(cs.squares_y - 1):          # inner corners, OpenCV order, rows from the top
            for i in range(nx):
                x, y = (i + 1) * cs.square_mm, (j + 1) * cs.square_mm
                th = np.deg2rad(cs.seam_deg) + x / R
                z = cs.z_bottom_mm + cs.height_mm - y
                pts[f"corner:{j * nx + i}"] = place(np.array(th), z, barrel_radius(th, z))
    pts.update(ring_points(layout.pedestal, 0.0, -1.0, chord))
    pts.update(ring_points(layout.cap, H, +1.0, chord))
    return pts


# ---- closed forms --------------------------------------------------------------------------
@pytest.mark.parametrize("layout", [ARUCO, CHARUCO], ids=["aruco-9x12", "charuco-20x12"])
def test_barrel_volume_and_sections_match_the_closed_form(layout):
    model, res = fit_surface(barrel_points(layout), layout, NO_MEMBRANE)
    V = barrel_volume()
    assert abs(res.soil_volume_mm3 / V - 1) < 5e-5, (res.soil_volume_mm3, V)
    assert res.z_top_mm - res.z_bottom_mm == pytest.approx(H, abs=1e-3)
    assert np.allclose(res.axis_dir, ROT[:, 2], atol=1e-6)
    z = res.section_z_mm - res.z_bottom_mm
    # ≤ 0.1 mm² in 3960 mm²; the largest where the fit extrapolates over the end gaps
    assert np.allclose(res.section_area_mm2, barrel_section_area(z), rtol=3e-4)
    assert res.fit_rms_mm < 0.01 and not res.warnings, res.warnings
    # the paper's faceted mesh through 12 (aruco) or 19 (charuco) points a row reads low
    assert -0.06 < res.faceted_volume_mm3 / V - 1 < -0.005


def test_faceted_volume_is_the_polygon_bias_of_the_ring_count():
    """Through n points a row on a cylinder the mesh holds (n/2π)·sin(2π/n) of the volume."""
    layout = TargetLayout(membrane_style="aruco",
                          membrane_aruco=ArucoGrid(rings=6, columns=16, z_first_mm=10, z_last_mm=130),
                          pedestal=MarkerRing(count=16, offset_mm=10), cap=MarkerRing(count=16, first_id=220, offset_mm=10))
    pts = {}
    g = layout.membrane_aruco
    for r, z in enumerate(g.ring_heights_mm()):
        for c in range(16):
            pts[f"marker:{r * 16 + c}"] = place(np.array(2 * np.pi * c / 16), z, R)
    for ring, z in ((layout.pedestal, -10.0), (layout.cap, H + 10.0)):
        for k, i in enumerate(ring.ids):
            pts[f"marker:{i}"] = place(np.array(2 * np.pi * k / 16), z, R)
    _, res = fit_surface(pts, layout, NO_MEMBRANE, marker_centres="surface")
    V = np.pi * R * R * H
    assert res.soil_volume_mm3 == pytest.approx(V, rel=1e-6)
    assert res.faceted_volume_mm3 / V == pytest.approx(16 / (2 * np.pi) * np.sin(2 * np.pi / 16), rel=1e-6)


def test_marker_centre_correction_is_the_sagitta():
    """A marker of half width a on a cylinder of radius r: the chord centre is r(1 − cos(a/r)) in."""
    r, a = 35.8, 3.0
    corners = np.array([[r * np.cos(t), r * np.sin(t), z] for t, z in
                        ((-a / r, 3), (a / r, 3), (a / r, -3), (-a / r, -3))])
    c = diagonals_centre(corners)
    assert np.linalg.norm(c[:2]) == pytest.approx(r * np.cos(a / r), abs=1e-9)
    fixed = marker_centre_to_surface(c[None], np.array([[1.0, 0, 0]]), a, 1 / r)
    assert np.linalg.norm(fixed[0, :2]) == pytest.approx(r, abs=1e-9)


def test_noise_averages_out():
    rng = np.random.default_rng(3)
    pts = {k: p + rng.normal(0, 0.01, 3) for k, p in barrel_points(CHARUCO).items()}
    _, res = fit_surface(pts, CHARUCO, NO_MEMBRANE)
    assert abs(res.soil_volume_mm3 / barrel_volume() - 1) < 2e-4
    assert 0.002 < res.fit_rms_mm < 0.012     # few spare degrees of freedom: below σ


def test_soil_mesh_is_watertight_and_holds_the_volume():
    model, res = fit_surface(barrel_points(ARUCO), ARUCO, NO_MEMBRANE)
    mesh = soil_mesh(model)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(res.soil_volume_mm3, rel=5e-4)


def test_outliers_are_left_out_and_named():
    pts = barrel_points(ARUCO)
    pts["marker:40"] = pts["marker:40"] + np.array([2.0, 0.0, 0.0])
    _, res = fit_surface(pts, ARUCO, NO_MEMBRANE)
    assert any("marker:40" in w for w in res.warnings)
    assert abs(res.soil_volume_mm3 / barrel_volume() - 1) < 1e-4


def test_too_few_points_is_an_error():
    pts = dict(list(barrel_points(ARUCO).items())[:5])
    with pytest.raises(ValueError, match="membrane points"):
        fit_surface(pts, ARUCO, NO_MEMBRANE)


# ---- the simulated world: exact target points, membrane thickness ----------------------------
def world_points(truth: dict) -> dict:
    """Membrane/platen points as triangulation would give them: marker centres at the corners'
    diagonals (on the chord plane), chessboard corners as they are."""
    return {k: (np.array(t["point"]) if "point" in t else diagonals_centre(np.array(t["corners"])))
            for k, t in truth.items() if t["group"] in ("membrane", "pedestal", "cap")}


def sheared_world(style: str, displacement_mm: float):
    from tests.fakes.world import sheared_world as world
    return world(style, displacement_mm)


@pytest.mark.parametrize("style", ["charuco", "aruco"])
def test_world_truth_points_give_the_true_soil_volume(style):
    """Barrelled (1.6 mm), sheared (0.6 mm slip across a 4 mm band), 0.3 mm membrane."""
    from tests.fakes.truth import target_truth
    w = sheared_world(style, 6.0)
    spec = w.specimen_geometry()
    V = spec.soil_volume()
    _, res = fit_surface(world_points(target_truth(w)), w.layout, SpecimenNominal())
    assert res.z_top_mm - res.z_bottom_mm == pytest.approx(spec.height, abs=0.002)
    assert np.allclose(res.axis_dir, spec.R[:, 2], atol=1e-6)
    # the band is narrower than the rows' spacing: sampling limits the volume to ~0.007 %
    assert abs(res.soil_volume_mm3 / V - 1) < 1e-4
    # ... and with the band's plane known (here from the truth) the slip is modelled
    band = (spec.to_global(spec.band_point[None])[0], spec.R @ spec.band_normal, spec.band_width)
    _, res = fit_surface(world_points(target_truth(w)), w.layout, SpecimenNominal(), shear_band=band)
    assert abs(res.soil_volume_mm3 / V - 1) < 5e-5


def test_unsheared_world_is_exact():
    from tests.fakes.truth import target_truth
    from tests.fakes.world import default_world
    w = default_world()
    _, res = fit_surface(world_points(target_truth(w)), w.layout, SpecimenNominal())
    assert abs(res.soil_volume_mm3 / w.specimen_geometry().soil_volume() - 1) < 1e-6


# ---- rendered sets' truth (skipped without /tmp/ds) ------------------------------------------
@pytest.mark.parametrize("name,tol", [("charuco_q_d6", 1e-4), ("aruco_q_d6", 5e-5),
                                      ("charuco_q_d0", 5e-5), ("charuco_h_d6", 1e-4),
                                      ("aruco_h_d6", 5e-5)])
def test_rendered_set_truth_points_give_the_true_soil_volume(name, tol):
    path = Path("/tmp/ds") / name / "truth.json"
    if not path.exists():
        pytest.skip(f"{path} not rendered")
    truth = json.loads(path.read_text())
    layout = TargetLayout(membrane_style=truth["layout"]["membrane_style"])
    _, res = fit_surface(world_points(truth["targets"]), layout, SpecimenNominal())
    assert abs(res.soil_volume_mm3 / truth["soil_volume_mm3"] - 1) < tol


# ---- the volume's uncertainty ----------------------------------------------------------------
def _without(pts: dict, keys) -> dict:
    return {k: v for k, v in pts.items() if k not in set(keys)}


def test_missing_points_near_a_shear_band_do_not_swing_the_volume():
    """15 of 299 corners missing around the band (as on the half-resolution rendered set) moved
    the volume 0.027 % when the Fourier order was half the columns; a quarter holds it."""
    from tests.fakes.truth import target_truth
    w = sheared_world("charuco", 6.0)
    spec = w.specimen_geometry()
    V = spec.soil_volume()
    pts = world_points(target_truth(w))
    band = spec.to_global(spec.band_point[None])[0], spec.R @ spec.band_normal
    corners = [k for k in pts if k.startswith("corner:")]
    dist = np.array([abs((pts[k] - band[0]) @ band[1]) for k in corners])
    near = [corners[i] for i in np.argsort(dist)[:15]]
    _, full = fit_surface(pts, w.layout, SpecimenNominal())
    _, gap = fit_surface(_without(pts, near), w.layout, SpecimenNominal())
    print(f"\nFourier order {full.fourier_order}: all corners {100 * (full.soil_volume_mm3 / V - 1):+.4f} %, "
          f"15 nearest the band missing {100 * (gap.soil_volume_mm3 / V - 1):+.4f} % "
          f"(jackknife σ {100 * gap.volume_jackknife_sigma_mm3 / V:.4f} %)")
    assert abs(gap.soil_volume_mm3 / V - 1) < 1e-4
    # the order the old default used is the unstable one: this is what the test guards against
    _, old = fit_surface(_without(pts, near), w.layout, SpecimenNominal(), fourier_order=10)
    assert abs(old.soil_volume_mm3 - gap.soil_volume_mm3) > abs(gap.soil_volume_mm3 - V)


def test_jackknife_sigma_sees_an_unresolved_band_and_not_a_smooth_barrel():
    from tests.fakes.truth import target_truth
    _, smooth = fit_surface(barrel_points(CHARUCO), CHARUCO, NO_MEMBRANE)
    w = sheared_world("charuco", 6.0)
    V = w.specimen_geometry().soil_volume()
    _, sheared = fit_surface(world_points(target_truth(w)), w.layout, SpecimenNominal())
    jk_smooth = smooth.volume_jackknife_sigma_mm3 / barrel_volume()
    jk_sheared = sheared.volume_jackknife_sigma_mm3 / V
    err = abs(sheared.soil_volume_mm3 / V - 1)
    print(f"\njackknife σ: smooth barrel {100 * jk_smooth:.5f} %, sheared sand {100 * jk_sheared:.4f} % "
          f"(its error from exact points {100 * err:.4f} %)")
    assert jk_smooth < 1e-5
    assert jk_sheared > 10 * jk_smooth
    assert 0.5 < jk_sheared / err < 4      # of the size of the error the band leaves


def test_propagated_point_sigma_matches_monte_carlo_refits():
    rng = np.random.default_rng(11)
    exact = barrel_points(CHARUCO)
    sig = {k: np.full(3, 0.004) for k in exact}
    _, res = fit_surface(exact, CHARUCO, NO_MEMBRANE, sigma=sig, jackknife_folds=0)
    vols = []
    for _ in range(40):
        noisy = {k: p + rng.normal(0, 0.004, 3) for k, p in exact.items()}
        vols.append(fit_surface(noisy, CHARUCO, NO_MEMBRANE, jackknife_folds=0)[1].soil_volume_mm3)
    mc = float(np.std(vols, ddof=1))
    print(f"\nvolume σ from σ = 4 µm points: propagated {res.volume_points_sigma_mm3:.2f} mm³, "
          f"40 Monte Carlo refits {mc:.2f} mm³")
    # 40 draws give σ to ±11 %
    assert res.volume_points_sigma_mm3 == pytest.approx(mc, rel=0.3)


# ---- markers given with their corners (the traps of issue 3's notes) -------------------------
def corner_points(truth: dict, centres: bool = True) -> dict:
    """What the pipeline triangulates: chessboard corners and every marker's four corners
    (``marker:<id>:<k>``), and (``centres``) each marker's centre as the mean of its corners."""
    out = {}
    for key, t in truth.items():
        if t["group"] not in ("membrane", "pedestal", "cap"):
            continue
        if "point" in t:
            out[key] = np.array(t["point"])
        else:
            for k, c in enumerate(t["corners"]):
                out[f"{key}:{k}"] = np.array(c)
            if centres:
                out[key] = np.mean(t["corners"], axis=0)
    return out


def _world_points_and_volume(world):
    from tests.fakes.truth import target_truth
    return target_truth(world), world.specimen_geometry().soil_volume()


def test_a_charuco_sheets_markers_with_their_corners_give_the_true_volume():
    """The sheet's markers' centres, each the mean of its own corners, made the fit read −0.30 %
    (their sagitta correction came from the surface's curvature between their own corners,
    which the centres then set: a loop of gain −1)."""
    truth, V = _world_points_and_volume(sheared_world("charuco", 6.0))
    pts = corner_points(truth)
    for use in (True, None, False):
        _, res = fit_surface(pts, TargetLayout(membrane_style="charuco"), SpecimenNominal(),
                             use_membrane_markers=use, jackknife_folds=0)
        assert abs(res.soil_volume_mm3 / V - 1) < 1e-4, (use, res.soil_volume_mm3 / V - 1)


def test_steel_cylinder_exact_marker_corners_and_centres_give_its_volume():
    """The rigid steel cylinder (a true cylinder): ArUco corners and centres by default read
    −0.086 % (the centres' unstable sagitta loop); the corners alone are exact."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from scenarios import SCENARIOS, world_of
    sc = SCENARIOS["steel_aruco_0"]
    truth, V = _world_points_and_volume(world_of(sc))
    for use in (None, True):
        _, res = fit_surface(corner_points(truth), sc.layout, sc.rig.specimen,
                             use_membrane_markers=use, jackknife_folds=0)
        assert abs(res.soil_volume_mm3 / V - 1) < 1e-5, (use, res.soil_volume_mm3 / V - 1)


def test_marker_corners_without_centres_give_the_same_volumes():
    """Corners alone (no ``marker:<id>``): the faceted mesh and the end rings take each marker's
    chord centre from its corners (this crashed the faceted mesh)."""
    truth, V = _world_points_and_volume(sheared_world("aruco", 6.0))
    layout = TargetLayout(membrane_style="aruco")
    _, with_c = fit_surface(corner_points(truth), layout, SpecimenNominal(), jackknife_folds=0)
    _, without = fit_surface(corner_points(truth, centres=False), layout, SpecimenNominal(),
                             jackknife_folds=0)
    assert not [w for w in without.warnings if "ring" in w], without.warnings
    assert without.soil_volume_mm3 == pytest.approx(with_c.soil_volume_mm3, rel=1e-9)
    assert without.faceted_volume_mm3 == pytest.approx(with_c.faceted_volume_mm3, rel=1e-9)
    assert -0.06 < without.faceted_volume_mm3 / V - 1 < -0.005


# corners of the unseen ChArUco sheet (22 × 12 squares of 10.22 mm) next to the shear band that
# its half-resolution photos never showed (they kink across the band)
UNSEEN_BAND_GAP = [50, 55, 70, 77, 90, 99, 110, 120, 130, 150, 170, 186, 191, 207, 208]


def test_a_gap_at_the_band_of_an_unseen_sheet_is_bridged_by_the_band_model():
    """Rows 10.2 mm apart: a smooth surface reads −0.027 % from every exact corner and −0.032 %
    without the 15 (no Fourier order, knot count or smoothing mends that: the band is not
    resolved); with the band's plane given (here the truth's) the slip step bridges the gap."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from scenarios import SCENARIOS, world_of
    sc = SCENARIOS["unseen_charuco6x6"]
    w = world_of(sc)
    truth, V = _world_points_and_volume(w)
    pts = _without(world_points(truth), [f"corner:{i}" for i in UNSEEN_BAND_GAP])
    spec = w.specimen_geometry()
    band = (spec.to_global(spec.band_point[None])[0], spec.R @ spec.band_normal, spec.band_width)
    _, smooth = fit_surface(pts, sc.layout, sc.rig.specimen, jackknife_folds=0)
    _, banded = fit_surface(pts, sc.layout, sc.rig.specimen, shear_band=band, jackknife_folds=0)
    print(f"\nunseen sheet, 15 corners at the band missing: smooth {100 * (smooth.soil_volume_mm3 / V - 1):+.4f} %, "
          f"band modelled {100 * (banded.soil_volume_mm3 / V - 1):+.4f} %")
    assert abs(banded.soil_volume_mm3 / V - 1) < 1e-4
    assert abs(banded.soil_volume_mm3 / V - 1) < abs(smooth.soil_volume_mm3 / V - 1) / 3


def _band_plane(spec):
    return spec.to_global(spec.band_point[None])[0], spec.R @ spec.band_normal, spec.band_width


def test_auto_band_bridges_the_gap_of_the_unseen_sheet():
    """``shear_band="auto"`` finds the band in the smooth fit's residuals (−0.032 % → within
    0.01 %), on the unseen sheet's gap and on a band of another dip, direction and height."""
    import sys
    from dataclasses import replace
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from scenarios import SCENARIOS, world_of
    from tests.fakes.clock import SimClock
    from tests.fakes.world import SHEARED_SAND, WorldConfig, default_world
    sc = SCENARIOS["unseen_charuco6x6"]
    w = world_of(sc)
    truth, V = _world_points_and_volume(w)
    pts = _without(world_points(truth), [f"corner:{i}" for i in UNSEEN_BAND_GAP])
    _, res = fit_surface(pts, sc.layout, sc.rig.specimen, shear_band="auto", jackknife_folds=0)
    assert "shear band found" in res.warnings[0]
    assert abs(res.soil_volume_mm3 / V - 1) < 1e-4

    cfg = WorldConfig()
    cfg = replace(cfg, specimen=replace(cfg.specimen, band_dip_deg=45.0, band_azimuth_deg=120.0,
                                        band_z_mm=80.0))
    clock = SimClock(speed=None)
    w = default_world(clock=clock, config=cfg)
    SHEARED_SAND.run(w, clock)
    truth, V = _world_points_and_volume(w)
    pts = world_points(truth)
    bp, bn, _ = _band_plane(w.specimen_geometry())
    corners = [k for k in pts if k.startswith("corner:")]
    near = sorted(corners, key=lambda k: abs((pts[k] - bp) @ bn))[:15]
    model, res = fit_surface(_without(pts, near), w.layout, SpecimenNominal(), shear_band="auto",
                             jackknife_folds=0)
    assert abs(res.soil_volume_mm3 / V - 1) < 1e-4
    s0, gx, gy, _ = model.band
    n_fit = model.axis_dir - gx * model.e1 - gy * model.e2
    assert np.degrees(np.arccos(abs(n_fit @ bn) / np.linalg.norm(n_fit))) < 3.0


def test_auto_band_finds_none_on_a_smooth_barrel_with_noise():
    rng = np.random.default_rng(5)
    pts = {k: p + rng.normal(0, 0.003, 3) for k, p in barrel_points(CHARUCO).items()}
    _, smooth = fit_surface(pts, CHARUCO, NO_MEMBRANE, jackknife_folds=0)
    _, auto = fit_surface(pts, CHARUCO, NO_MEMBRANE, shear_band="auto", jackknife_folds=0)
    assert not any("band" in w for w in auto.warnings), auto.warnings
    assert auto.soil_volume_mm3 == smooth.soil_volume_mm3


def test_auto_band_leaves_out_the_corners_inside_it():
    """The chessboard corners the found band contains are named and left out of the fit: they
    lie near the true band plane, and no corner far from it is among them."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from scenarios import SCENARIOS, world_of
    sc = SCENARIOS["unseen_charuco6x6"]
    w = world_of(sc)
    truth, _ = _world_points_and_volume(w)
    pts = world_points(truth)
    _, res = fit_surface(pts, sc.layout, sc.rig.specimen, shear_band="auto", jackknife_folds=0)
    bp, bn, _ = _band_plane(w.specimen_geometry())
    d = {k: abs((pts[k] - bp) @ bn) for k in pts if k.startswith("corner:")}
    assert len(res.in_band) >= 5 and all(k.startswith("corner:") for k in res.in_band)
    assert max(d[k] for k in res.in_band) < 3.5          # the assumed half width 2.5 mm + the
    assert "inside it left out" in res.warnings[0]       # found plane's offset
    # corners well inside the band are all caught
    assert {k for k, v in d.items() if v < 1.0} <= set(res.in_band)
