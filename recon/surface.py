"""Soil surface, volume and horizontal sections from the membrane targets' 3D points: the fit.

One smooth closed surface is fitted to every membrane target at once, in a specimen frame whose
axis is the end faces' normal: the outer membrane radius ``r(θ, s) = Σ c_km B_k(s) F_m(θ)``, a
Fourier series in θ (order from the column count) times cubic B-splines in s (height along the
axis, knots over the whole soil height), by one regularised linear least squares. Membrane
targets ARE on the membrane's outer surface (marker centres after the chord-plane correction).

Ends: each end face comes from its platen ring (``recon.specimen_geometry``). In the gaps
between the last target rows and the end faces, the spline is constrained (heavily weighted
rows) to meet the platen: the soil radius at an end face = ring surface radius − t0 (markers on
a membrane-covered platen, or a platen as large as the unstretched membrane; override with
``end_radius_offset_mm``). Over an 8–12 mm gap the barrel departs from the platen by ~0.1 mm
at the last row; the constrained cubic follows sin²-like growth to a few µm, ~1e-5 of the
volume (measured in tests/test_recon_surface.py).

Shear bands: a band narrower than the rows' spacing (the simulated sand: 4 mm wide, rows 9–12
mm apart) cannot be resolved by a smooth surface; at 0.6 mm slip that limits the volume to
~±0.007 % from exact points. Given the band's plane (``shear_band``: e.g. from local strains),
a smooth step of the horizontal slip is added and the error drops to ~0.004 %. On a sheet of
10.2 mm squares (the unseen ChArUco scenario) a smooth surface reads −0.027 % from every exact
corner and −0.032 % without the 15 next to the band that its photos never show: no Fourier
order, knot count or smoothing mends that without moving the other sets. ``shear_band="auto"``
searches the band's plane in the smooth fit's residuals (``recon.surface_basis.search_band``;
half width assumed 2.5 mm): −0.005 % there from exact points, −0.005 % from the reconstructed
ones (smooth: −0.035 %); it costs 1–3 s, so it is not the default.

The parts: ``recon.specimen_geometry`` (marker centres moved onto the surface, end faces from
the platen rings, the axis), ``recon.membrane_layout`` (the targets' places on the unstretched
membrane), ``recon.surface_basis`` (B-splines × Fourier), ``recon.surface_model`` (the fitted
surfaces and the membrane's thickness), this module (the fit), ``recon.volume`` (volume,
sections, faceted volume, meshes) and ``recon.volume_sigma`` (the volume's σ). The public
names of the unsplit module are importable from here. Lengths mm, angles radians.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.polynomial.legendre import leggauss
from scipy.linalg import cho_factor

from recon.membrane_layout import MembraneTarget, membrane_targets
from recon.rig import SpecimenNominal
from recon.specimen_geometry import (EndFace, centres_from_corners, cylinder_axis, fit_ring,
                                     marker_centre_to_surface, ring_face)
from recon.surface_basis import band_columns, design, search_band, uniform_knots
from recon.surface_model import SurfaceModel
from recon.targets import TargetLayout
from recon.volume import faceted_volume, soil_mesh, soil_volume
from recon.volume_sigma import (jackknife_volume_sigma, point_volume_gradient, points_volume_sigma,
                                volume_gradient)

__all__ = [
    "fit_surface", "SurfaceResult", "SurfaceModel", "EndFace", "MembraneTarget",
    "marker_centre_to_surface", "fit_ring", "membrane_targets", "soil_volume", "faceted_volume",
    "soil_mesh",
]


@dataclass(frozen=True)
class SurfaceResult:
    """What ``fit_surface`` measured: volumes (mm³), the axis and sections, the fit's residuals."""

    soil_volume_mm3: float
    faceted_volume_mm3: float        # the paper's faceted mesh through the target rows, fans at the ends
    axis_point: np.ndarray           # point of the axis nearest the global origin
    axis_dir: np.ndarray
    z_bottom_mm: float               # end faces along the axis from axis_point
    z_top_mm: float
    section_z_mm: np.ndarray         # along the axis from axis_point
    section_area_mm2: np.ndarray     # soil section ⟂ axis
    fit_rms_mm: float
    residuals_mm: dict[str, float]   # signed normal distance from the fitted surface (membrane),
                                     # from the fitted circle (pedestal, cap)
    warnings: tuple[str, ...]
    # grouped-jackknife standard error of the volume over the membrane points (mm³): how much the
    # volume depends on which points happen to be measured, i.e. the surface model's sampling
    # error (a band or bulge the rows do not resolve); NaN when not computed
    volume_jackknife_sigma_mm3: float = float("nan")
    volume_points_sigma_mm3: float = float("nan")   # from the points' σ (``sigma``), linearised
    fourier_order: int = 0
    # ∂V/∂X (mm²) of every point the volume depends on (``volume_sigma.point_volume_gradient``)
    volume_gradient: dict[str, np.ndarray] | None = None
    # membrane targets inside a shear band found by "auto" (left out of the fit: not material
    # points there)
    in_band: tuple[str, ...] = ()

    def volume_change(self, shift: dict[str, np.ndarray]) -> float:
        """The soil volume's first-order change (mm³) when points move by ``shift`` (key → mm)."""
        g = self.volume_gradient or {}
        return float(sum(g[k] @ np.asarray(v, float) for k, v in shift.items() if k in g))


def fit_surface(points: dict[str, np.ndarray], layout: TargetLayout, specimen: SpecimenNominal,
                *, marker_centres: Literal["chord", "surface"] = "chord",
                use_membrane_markers: bool | None = None, fourier_order: int | None = None,
                smoothing: float = 1e-3, end_weight: float = 10.0,
                end_radius_offset_mm: float | None = None, iterations: int = 3,
                outlier_mm: float = 0.25, s_intervals: int | None = None,
                membrane_anchored: bool = True, spare_rows: int = 1,
                shear_band: tuple[np.ndarray, np.ndarray, float] | Literal["auto"] | None = None,
                band_accept: float = 0.5, band_floor_mm: float = 0.002,
                jackknife_folds: int = 10, sigma: dict[str, np.ndarray] | None = None,
                ) -> tuple[SurfaceModel, SurfaceResult]:
    """Fit the membrane surface to 3D target points (global mm) and integrate the soil volume.

    ``points``: "marker:<id>" (centres), "marker:<id>:<k>" (a marker's corners, OpenCV order)
    and "corner:<id>" (chessboard corners) → (3,); other keys are ignored.
    ``marker_centres``: "chord" for triangulated centres (diagonals' intersection: corrected
    onto the surface; a marker given by its four corners alone gets their mean, for the end
    rings and the faceted mesh), "surface" when they already are surface points.
    ``use_membrane_markers``: whether the membrane markers' centres enter the fit (their
    corners always do), default True for an ArUco membrane, False for a ChArUco sheet (its
    chessboard corners are unbiased and denser; its markers' centres only add the detector's
    bias). A centre whose marker has any corner in ``points`` is left out either way: it adds
    no data and its sagitta correction is unstable (see ``recon.specimen_geometry``).
    ``smoothing``: weight of the surface's bending energy relative to the data (dimensionless,
    per unit area). ``end_weight``: weight of the platen-radius rows. ``outlier_mm``: points
    farther than this (and than 6 robust σ) from the first fit are left out and named.
    ``s_intervals``: B-spline intervals along the axis (default: rows − 1, knots at the rows).
    ``membrane_anchored``: the membrane's layout heights 0 and H0 stay at the end faces.
    ``shear_band``: (point, unit normal, half width), global mm, of a known shear band (e.g. from
    the local strains): adds a smooth step of the soil's horizontal slip across it to the
    surface, which the targets' row spacing cannot resolve on its own (see the module notes).
    "auto": the band is searched for in the smooth fit's residuals and modelled if it removes
    more than ``band_accept`` of their squares and more than ``band_floor_mm`` RMS over the
    points (a warning says so; the jackknife σ then holds the found plane fixed); membrane
    targets within its half width are then left out (``SurfaceResult.in_band``).
    ``fourier_order``: default a quarter of the membrane's columns (≥ 4 points per shortest
    wavelength round the specimen). Half the columns (all the row can carry) made the fit nearly
    square per row: on the sheared sand 15 unresolved corners of 299 moved the volume by 0.027 %.
    ``jackknife_folds``: the membrane points are split into this many folds; the surface is
    refitted without each (a downdate of the normal equations, the other choices held) and the
    spread of those volumes gives ``volume_jackknife_sigma_mm3`` (0 or 1: not computed).
    ``sigma``: standard uncertainties (mm per global axis) of the points, keyed like ``points``:
    propagated linearly to ``volume_points_sigma_mm3`` (membrane points through the fit, ring
    points through their end face's height), treating the points as independent.
    """
    warnings: list[str] = []
    points_given = points
    targets = membrane_targets(layout)
    R0, t0 = specimen.diameter_mm / 2, specimen.membrane_mm
    on_surface = marker_centres == "surface"
    if not on_surface:
        points = {**points, **centres_from_corners(points)}
    if use_membrane_markers is None:
        use_membrane_markers = layout.membrane_style == "aruco"

    def centre_used(key: str) -> bool:
        return bool(use_membrane_markers) and not any(f"{key}:{k}" in points for k in range(4))

    mem = [t for k, t in targets.items() if k in points
           and (t.kind == "corner" or centre_used(k))]
    if len(mem) < 12:
        raise ValueError(f"surface fit: {len(mem)} membrane points measured; need ≥ 12 "
                         f"(membrane style {layout.membrane_style!r})")
    P_raw = np.array([points[t.key] for t in mem], float)
    Z = np.array([t.Z for t in mem])
    half = np.array([t.half for t in mem])
    is_marker = np.array([t.kind == "marker" for t in mem])

    # axis and ends
    up0 = cylinder_axis(P_raw)[1]
    bottom, res_b = ring_face(points, layout.pedestal, "pedestal", up0, on_surface, warnings)
    top, res_t = ring_face(points, layout.cap, "cap", up0, on_surface, warnings)
    if bottom is not None and top is not None:
        d = bottom.normal + top.normal
        d /= np.linalg.norm(d)
        a = 0.5 * (bottom.centre + top.centre)
    else:
        a, d = cylinder_axis(P_raw)
    a = a - (a @ d) * d                          # the axis point nearest the global origin
    e1 = np.array([1.0, 0.0, 0.0]) - d[0] * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    frame = SurfaceModel(a, d, e1, e2, np.zeros(8), 0, np.zeros(4), np.zeros(8), 0, np.zeros(4),
                         None, None, R0, t0)  # type: ignore[arg-type]
    theta, s, rho = frame.to_frame(P_raw)
    # rows that set the knots: the chessboard corners' when there are any (ChArUco markers sit
    # between them and, uncorrected, would make the surface zig-zag by their sagitta)
    rows_s = np.unique(np.round(Z[~is_marker] if (~is_marker).sum() >= 12 else Z, 3))
    spacing = float(np.median(np.diff(rows_s))) if len(rows_s) > 1 else float(np.ptp(s))
    map_M = min(2, fourier_order or 2)
    if bottom is None:   # the global frame's origin is the nominal pedestal face centre
        bottom = EndFace(a.copy(), d.copy(), R0 + t0, float("nan"), 0, False)
    if top is None:      # where the membrane's layout reaches the nominal height
        kn = uniform_knots(s.min(), s.max(), max(1, int(np.ptp(s) / spacing) // 3))
        c = np.linalg.lstsq(design(theta, s, kn, map_M), Z, rcond=None)[0]
        ss = np.linspace(s.min(), s.max() + 0.5 * specimen.height_mm, 2000)
        Zs = design(np.zeros_like(ss), ss, kn, map_M) @ c
        s_top = float(np.interp(specimen.height_mm, Zs, ss))
        top = EndFace(a + s_top * d, d.copy(), R0 + t0, float("nan"), 0, False)
        warnings.append(f"cap ring not measured: top face placed at s = {s_top:.2f} mm, where the "
                        f"membrane's layout reaches the nominal height {specimen.height_mm} mm")
    frame = replace(frame, bottom=bottom, top=top)
    s_lo, s_hi = frame.s_bottom, frame.s_top
    if not (s.min() > s_lo - 1.0 and s.max() < s_hi + 1.0):
        warnings.append(f"membrane points span s = {s.min():.1f}…{s.max():.1f} mm beyond the end "
                        f"faces {s_lo:.1f}…{s_hi:.1f} mm: check the ring offsets")

    # basis sizes from the layout
    # knots follow the data rows: interior knots at evenly spaced fractional row indices, so
    # that no interval is empty; n_rows − 1 intervals interpolate in s (not-a-knot-like)
    row_s = np.array([np.mean(s[np.isclose(Z, z, atol=1e-3)]) for z in rows_s])
    if not np.all(np.diff(row_s) > 0):
        raise ValueError("surface fit: the membrane rows are not in order along the axis: "
                         "check the layout (ring heights, sheet orientation)")
    n_int = s_intervals or max(2, len(rows_s) - 1 - spare_rows)
    inner = np.interp(np.linspace(0, len(rows_s) - 1, n_int + 1)[1:-1], np.arange(len(rows_s)), row_s)
    knots = np.concatenate([[s_lo] * 4, inner, [s_hi] * 4])
    # columns of points round the specimen (the sheet's seam has none)
    columns = (layout.membrane_aruco.columns if layout.membrane_style == "aruco"
               else layout.membrane_charuco.squares_x - 1)
    if fourier_order is None:
        fourier_order = max(2, columns // 4)
    M = fourier_order

    # material map Z(θ, s), for ds/dZ; anchored: layout height 0 at the pedestal face and H0 at
    # the cap face (the membrane is held by the platens), which makes the membrane shell's volume
    # that of the unstretched membrane whatever the stretch distribution
    map_knots = uniform_knots(s_lo, s_hi, max(1, int(round(n_int / 3))))
    A_map, z_map = design(theta, s, map_knots, map_M), Z
    if membrane_anchored:
        th_a = np.arange(4 * map_M + 4) * (2 * np.pi / (4 * map_M + 4))
        w_a = np.sqrt(10.0 * len(Z) / len(th_a))
        A_map = np.vstack([A_map] + [w_a * design(th_a, frame.end_plane_s(f, th_a, R0)[0], map_knots, map_M)
                                     for f in (bottom, top)])
        z_map = np.concatenate([Z, np.zeros_like(th_a), np.full_like(th_a, w_a * specimen.height_mm)])
    map_coef = np.linalg.lstsq(A_map, z_map, rcond=None)[0]

    # end-constraint rows and the smoothing penalty (quadrature over the surface)
    n_c = 4 * M + 4
    th_c = np.arange(n_c) * (2 * np.pi / n_c)
    off = -t0 if end_radius_offset_mm is None else end_radius_offset_mm
    xg, wg = leggauss(3)
    h_int = np.diff(knots[3:-3])
    s_q = (knots[3:-4, None] + 0.5 * h_int[:, None] * (xg + 1)).ravel()
    w_s = (0.5 * h_int[:, None] * wg).ravel()
    n_q = 2 * M + 4
    th_q = np.arange(n_q) * (2 * np.pi / n_q)
    TQ, SQ = np.meshgrid(th_q, s_q)
    wq = (np.outer(w_s, np.full(n_q, 2 * np.pi * R0 / n_q))).ravel()
    D_ss = design(TQ, SQ, knots, M, ds=2)
    D_st = design(TQ, SQ, knots, M, ds=1, dth=1) / R0
    D_tt = design(TQ, SQ, knots, M, dth=2) / R0 ** 2
    area = 2 * np.pi * R0 * (s_hi - s_lo)
    lam = smoothing * len(mem) / area
    Pen = lam * (D_ss.T @ (wq[:, None] * D_ss) + 2 * D_st.T @ (wq[:, None] * D_st)
                 + D_tt.T @ (wq[:, None] * D_tt))

    keep = np.ones(len(mem), bool)
    band = None
    auto_band = isinstance(shear_band, str)
    if auto_band and shear_band != "auto":
        raise ValueError(f"shear_band={shear_band!r}: expected None, 'auto' or (point, normal, half width)")
    if shear_band is not None and not auto_band:      # plane (point, normal) and half width, global → s = s0 + gx x + gy y
        bp, bn, bw = np.asarray(shear_band[0], float), np.asarray(shear_band[1], float), float(shear_band[2])
        nf = np.array([bn @ e1, bn @ e2, bn @ d])
        band = ((bp - a) @ bn / nf[2], -nf[0] / nf[2], -nf[1] / nf[2], bw)
    P = P_raw.copy()
    model = None
    for it in range(max(1, iterations)):
        if model is not None and is_marker.any() and not on_surface:
            th_m, s_m = frame.to_frame(P[is_marker])[:2]
            n, kL, kN, gt, gs = model.outer_normal_curvature(th_m, s_m)
            dth = half[is_marker] / (R0 + t0)         # sheet wrapped on the unstretched outer surface
            dsz = half[is_marker] * model.axial_stretch(th_m, s_m)
            P[is_marker] = marker_centre_to_surface(P_raw[is_marker], n, dth * gt, kL / gt ** 2,
                                                    dsz * gs, kN / gs ** 2)
        theta, s, rho = frame.to_frame(P)
        A = design(theta, s, knots, M)
        if band is not None:
            A = np.hstack([A, band_columns(theta, s, R0 + t0, band)])
        rows_c, rhs_c = [], []
        for face in (bottom, top):
            sc, _ = frame.end_plane_s(face, th_c, R0)
            # the end circle (soil radius) in the frame, centred where the ring's axis meets it
            c_rel = face.centre - a
            ex, ey = c_rel @ e1, c_rel @ e2
            R_end = face.ring_radius_mm + off
            r_in = ex * np.cos(th_c) + ey * np.sin(th_c) + np.sqrt(
                R_end ** 2 - (ex * np.sin(th_c) - ey * np.cos(th_c)) ** 2)
            if model is None:
                r_s = np.zeros_like(th_c)
                lam_ax = _inv(design(th_c, sc, map_knots, map_M, 1) @ map_coef)
            else:
                r_s = model.outer_radius(th_c, sc, ds=1)
                lam_ax = model.axial_stretch(th_c, sc)
            lam_z = lam_ax * np.sqrt(1 + r_s ** 2)
            t_end = t0 * R0 / (r_in * lam_z)
            C = design(th_c, sc, knots, M)
            rows_c.append(C if band is None else np.hstack([C, np.zeros((len(C), 2))]))
            rhs_c.append(r_in + t_end * np.sqrt(1 + r_s ** 2))
        wc = np.sqrt(end_weight * keep.sum() / (len(rows_s) * n_c))   # ≈ end_weight rows of data
        Ak = A[keep]
        PenB = Pen if band is None else np.pad(Pen, ((0, 2), (0, 2)))
        lhs = Ak.T @ Ak + PenB + wc ** 2 * sum(C.T @ C for C in rows_c)
        rhs = Ak.T @ rho[keep] + wc ** 2 * sum(C.T @ r for C, r in zip(rows_c, rhs_c))
        sol = np.linalg.solve(lhs, rhs)
        coef = sol[:Pen.shape[0]]
        model = SurfaceModel(a, d, e1, e2, knots, M, coef, map_knots, map_M, map_coef,
                             bottom, top, R0, t0, band,
                             (0.0, 0.0) if band is None else tuple(map(float, sol[-2:])))
        res = rho - A @ sol
        if it == 0 and outlier_mm is not None:
            mad = 1.4826 * np.median(np.abs(res - np.median(res)))
            bad = np.abs(res) > max(outlier_mm, 6 * mad)
            if bad.any():
                keep = ~bad
                warnings.append("left out of the surface fit (off the surface by > "
                                f"{max(outlier_mm, 6 * mad):.2f} mm): "
                                + ", ".join(f"{mem[i].key} ({res[i]:+.2f} mm)" for i in np.flatnonzero(bad)))
    if auto_band:
        res_k = (rho - A @ sol)[keep]
        found, gain = search_band(A[keep], res_k, cho_factor(lhs), theta[keep], s[keep], R0 + t0,
                                  (s_lo, s_hi), columns, min_share=0.5 * band_accept)
        share = gain / max(float(res_k @ res_k), 1e-300)
        if share > band_accept and gain > len(res_k) * band_floor_mm ** 2:
            s0, gx, gy, w = found
            normal = d - gx * e1 - gy * e2
            # a chessboard corner inside the band sits in sheared sheet: the crossing of edges
            # that the band kinks is not the image of a material point, in the same way in
            # every view (unseen ChArUco sheet at quarter resolution: 49 µm RMS within 1.5 mm of
            # the plane, 3 µm beyond 5 mm). (ArUco markers the band bends are dropped by the
            # detector; leaving out their corners here as well made the strain maps noisier.)
            dist = (s - s0 - (R0 + t0) * (gx * np.cos(theta) + gy * np.sin(theta))) \
                / np.sqrt(1.0 + gx * gx + gy * gy)
            in_band = frozenset(t.key for t, inside in zip(mem, np.abs(dist) < w)
                                if inside and t.key.startswith("corner:"))
            model, result = fit_surface(
                {k: v for k, v in points_given.items() if k not in in_band},
                layout, specimen, marker_centres=marker_centres,
                use_membrane_markers=use_membrane_markers, fourier_order=fourier_order,
                smoothing=smoothing, end_weight=end_weight, end_radius_offset_mm=end_radius_offset_mm,
                iterations=iterations, outlier_mm=outlier_mm, s_intervals=s_intervals,
                membrane_anchored=membrane_anchored, spare_rows=spare_rows,
                shear_band=(a + s0 * d, normal / np.linalg.norm(normal), w),
                jackknife_folds=jackknife_folds, sigma=sigma)
            note = (f"shear band found in the membrane points (it removes {100 * min(share, 1.0):.0f} % "
                    f"of a smooth surface's squared residuals; half width {w:.1f} mm assumed)")
            if in_band:
                note += f"; {len(in_band)} membrane targets inside it left out"
            # the paper's faceted mesh has no band model: it takes every row's points as they are
            return model, replace(result, warnings=(note,) + result.warnings,
                                  in_band=tuple(sorted(in_band)),
                                  faceted_volume_mm3=faceted_volume(points, layout, model))
    if model.band is not None:
        s0, gx, gy, _ = model.band
        dip = np.rad2deg(np.arctan(np.hypot(gx, gy)))
        warnings.append(f"shear band modelled: plane at s = {s0:.1f} mm on the axis, dipping "
                        f"{dip:.0f}° towards azimuth {np.rad2deg(np.arctan2(gy, gx)) % 360:.0f}°; "
                        f"horizontal slip {np.hypot(*model.band_coef):.2f} mm")
    theta, s, rho = model.to_frame(P)
    n, *_ = model.outer_normal_curvature(theta, s)
    r_fit = model.outer_radius(theta, s)
    cosn = np.einsum("ij,ij->i", n, (model.to_global(theta, s, 1.0) - model.to_global(theta, s, 0.0)))
    res = (rho - r_fit) * cosn
    resid = {t.key: float(r) for t, r in zip(mem, res)}
    fit_rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    resid.update(res_b)
    resid.update(res_t)

    vol, z_sec, a_sec = soil_volume(model)
    vgrad = volume_gradient(model, lhs.shape[0])      # ∂V/∂(unknowns), shared by both
    jk_sigma = float("nan")
    if jackknife_folds > 1:
        jk_sigma = jackknife_volume_sigma(model, A, rho, keep, lhs, rhs, jackknife_folds, vgrad)
    grad = point_volume_gradient(model, mem, A, keep, lhs, theta, points, layout, vgrad)
    pts_sigma = float("nan") if sigma is None else points_volume_sigma(grad, sigma)
    faceted = faceted_volume(points, layout, model)
    if fit_rms > 0.1:
        warnings.append(f"membrane points {fit_rms:.3f} mm RMS from the fitted surface "
                        "(expected ≲ 0.03 mm): check the triangulation and the layout")
    _coverage_warnings(theta[keep], columns, warnings)
    result = SurfaceResult(vol, faceted, a, d, model.s_bottom, model.s_top, z_sec, a_sec,
                           fit_rms, resid, tuple(warnings), jk_sigma, pts_sigma, M, grad)
    return model, result


def _inv(x):
    """1 / x with x floored at 1e-6 (a material map's dZ/ds, for the axial stretch)."""
    return 1.0 / np.maximum(x, 1e-6)


def _coverage_warnings(theta, columns: int, warnings: list) -> None:
    """Name azimuth gaps wider than 3 column spacings (the seam's one-square gap is fine)."""
    th = np.sort(np.mod(theta, 2 * np.pi))
    gaps = np.diff(np.concatenate([th, [th[0] + 2 * np.pi]]))
    limit = 3 * 2 * np.pi / columns
    if gaps.max() > limit:
        i = int(np.argmax(gaps))
        warnings.append(f"no membrane points between azimuths {np.rad2deg(th[i]):.0f}° and "
                        f"{np.rad2deg(th[i] + gaps[i]) % 360:.0f}°: the surface there is interpolated")
