"""A photo set's detections → camera poses, cell, 3D membrane targets and soil volume.

Steps (method.md): bundle adjustment of the poses and cell stickers against the control
targets (in air) → the cell quadric fitted to the sticker corners → every water observation
traced through both walls → ray-distance triangulation (Eq. 28) → refinement minimising
reprojection error through the cell → one smooth closed surface → soil volume, faceted volume,
section areas. Pure: takes detections and typed configuration, returns a ``Reconstruction``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from recon.bundle import BundleResult, adjust
from recon.camera import CameraModel, Pose
from recon.cell import CellQuadric, fit_cell_quadric
from recon.observations import ImageDetections, corner_key, marker_key
from recon.refraction import RefractiveIndices, sighting_rays, trace_into_water
from recon.rig import RigGeometry
from recon.surface import SurfaceModel, SurfaceResult, fit_surface
from recon.targets import TargetLayout
from recon.rig_sensitivity import WallCheck, rig_sensitivities
from recon.triangulate import ray_distance_triangulate, refine_through_cell
from recon.uncertainty import (DETECTION_BIAS_PX, ScaleCheck, detection_bias_shift,
                               point_sigma_factor, pooled, ring_circle_check)


class ReconstructionError(ValueError):
    """The photo set cannot give a trustworthy volume; the message says why."""


@dataclass(frozen=True)
class ReconOptions:
    refine: bool = True              # reprojection refinement through the cell after Eq. 28
    refine_cell: bool = False        # … jointly with the cell quadric (sticker fit as its prior)
    min_rays: int = 3
    max_point_rms_px: float = 1.0    # a water point whose sightings disagree more is rejected
    outlier_sigma: float = 4.0       # sightings beyond this many robust σ of all residuals …
    outlier_floor_px: float = 0.25   # … and beyond this many px are rejected before the final fit
    # pedestal/cap ring radius vs nominal before a warning. The rings measure to a few µm (≤ 7.5
    # µm off on every rendered set, quarter resolution included); a wall 1.65 mm too thin or thick
    # moves them ≈ 35 µm and the volume ≈ 0.2 %. Set it to how well the platens' diameter is known
    ring_radius_tol_mm: float = 0.02
    # the wall the water sightings fit best vs the rig file's, before a warning (mm; or 5σ if
    # more). The estimate came within 0.05 mm of the true wall at half resolution and 0.18 mm at
    # quarter from any rig-file wall between 8 and 11 mm; the volume moves ≈ 0.13 % per mm
    wall_tol_mm: float = 0.3
    # search the membrane points for a shear band and model its step (fit_surface's "auto"):
    # the rows of targets cannot resolve a band between them on their own (unseen 10 mm ChArUco
    # sheet: −0.035 % → −0.005 %); a band is modelled only where it explains the residuals
    find_shear_band: bool = True
    # the image noise σ0 of the refinement's covariance estimated apart for a sheet's X-corners and
    # for marker corners (pooled otherwise)
    sigma_per_kind: bool = True


@dataclass
class Reconstruction:
    bundle: BundleResult
    cell: CellQuadric
    cell_report: dict
    points: dict[str, np.ndarray]            # water targets (global mm)
    sigma: dict[str, np.ndarray]             # their standard uncertainties (mm per axis): the
                                             # measurement's, from the adjustment
    # each point's shift per unit of the rig file's wall (mm) and indices: an error common to
    # every point, left out of ``sigma`` (a wall 0.03 mm off moves the 6.5″ cell's points ≈ 1.7
    # µm radially); sigma_rig: those shifts at the rig file's stated *_sigma, combined
    point_per_rig_unit: dict[str, dict[str, np.ndarray]]
    sigma_rig: dict[str, np.ndarray]
    # board corners within the shear band's half width (fit_surface's ``in_band``): left out of
    # ``points`` and the volume (their X-corners are crossings of edges the band kinks, off by
    # 2–30 µm the same way in every view), kept for strain maps across the band
    band_points: dict[str, np.ndarray]
    band_sigma: dict[str, np.ndarray]
    n_rays: dict[str, int]
    point_rms_px: dict[str, float]
    unresolved: dict[str, str]               # key → reason
    surface_model: SurfaceModel | None
    surface: SurfaceResult | None
    volume_sigma_mm3: float                  # total: √(points² + model² + rig² + detector²)
    volume_sigma_points_mm3: float           # the points' σ propagated through the surface fit
    volume_sigma_model_mm3: float            # the surface's sampling error (grouped jackknife)
    volume_sigma_rig_mm3: float              # the rig file's wall and indices, to their σ
    volume_sigma_detector_mm3: float         # a bias common to the detector's points
    volume_per_rig_unit: dict[str, float]    # dV/dp (mm³ per mm of wall, per unit of index)
    marker_sigma_check: ScaleCheck           # rings' scatter / σ; > 1 scaled the marker corners' σ
    wall_check: WallCheck | None             # the wall thickness the water sightings prefer
    timings_s: dict[str, float]
    warnings: list[str] = field(default_factory=list)


def _water_groups(layout: TargetLayout) -> set[int]:
    groups = layout.ids_by_group()
    ids = set(groups["pedestal"]) | set(groups["cap"])
    if layout.membrane_style == "aruco":
        # a ChArUco sheet's own markers are left out: on exact points they help a little
        # (unseen 10 mm sheet −0.027 → −0.008 %), but measured they make the volume worse
        # (unseen +0.032 %, default sheet quarter resolution +0.046 %, unsheared +0.039 %): the
        # fit is unweighted and their corners are the less accurate kind
        ids |= set(groups["membrane"])
    return ids


def water_observations(detections: list[ImageDetections], poses: list[Pose | None],
                       layout: TargetLayout):
    """(keys, image index, point index, uv) of every usable water sighting.

    Markers in water are measured at their four corners (``marker:<id>:<k>``), which lie on
    the curved surface and refine without bias; a marker's centre in the image is not the image
    of any fixed point of it (the chord plane's centre moves under non-projective refraction).
    A ChArUco sheet adds its inner chessboard corners (``corner:<id>``)."""
    water_ids = np.array(sorted(_water_groups(layout)), int)
    # each sighting's target as one integer: 4·id + k for marker corners, −1 − id for corners
    codes, img, uv = [np.zeros(0, int)], [np.zeros(0, int)], [np.zeros((0, 2))]
    for i, det in enumerate(detections):
        if poses[i] is None:
            continue
        mids = np.asarray(det.marker_ids, int).reshape(-1)
        quads = np.asarray(det.marker_corners, float).reshape(-1, 4, 2)
        use = np.isin(mids, water_ids) & np.isfinite(quads).all(axis=(1, 2))
        cids = np.asarray(det.corner_ids, int).reshape(-1)
        codes += [(4 * mids[use][:, None] + np.arange(4)).ravel(), -1 - cids]
        uv += [quads[use].reshape(-1, 2), np.asarray(det.corner_points, float).reshape(-1, 2)]
        img.append(np.full(4 * int(use.sum()) + len(cids), i))
    codes = np.concatenate(codes)
    # point indices in order of first sighting
    uniq, first, inv = np.unique(codes, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(uniq), int)
    rank[order] = np.arange(len(uniq))
    keys = [f"{marker_key(c // 4)}:{c % 4}" if c >= 0 else corner_key(-1 - c)
            for c in uniq[order].tolist()]
    return keys, np.concatenate(img), rank[inv.reshape(-1)], np.concatenate(uv)


def marker_centres_from_corners(points: dict[str, np.ndarray], sigma: dict[str, np.ndarray]):
    """``marker:<id>`` = mean of its four triangulated corners (the chord-plane centre), for
    markers whose four corners all resolved; σ of the mean from the corners' σ."""
    groups: dict[str, list[str]] = {}
    for key in points:
        if key.count(":") == 2:
            groups.setdefault(key.rsplit(":", 1)[0], []).append(key)
    centres, sig = {}, {}
    for base, ks in groups.items():
        if len(ks) == 4:
            centres[base] = np.mean([points[k] for k in ks], axis=0)
            sig[base] = np.sqrt(np.sum([sigma[k] ** 2 for k in ks], axis=0)) / 4
    return centres, sig


def _detector_volume_sigma(response, corner_points, keys, key_index, ref, model, layout) -> float:
    """σ of the volume from a detection bias common to a kind of target (recon.uncertainty):
    the membrane's points moved radially, each end ring's axially, by the bias at its worst;
    the three combined as independent."""
    groups = layout.ids_by_group()
    ring_of = {i: g for g in ("pedestal", "cap") for i in groups[g]}
    P = np.array([corner_points.get(k, np.full(3, np.nan)) for k in keys])
    rel = np.where(np.isfinite(P), P, 0.0) - model.axis_point
    radial = rel - np.outer(rel @ model.axis_dir, model.axis_dir)
    radial /= np.maximum(np.linalg.norm(radial, axis=1), 1e-9)[:, None]
    part = np.array([ring_of.get(int(k.split(":")[1]), "membrane") if k.startswith("marker:")
                     else "membrane" for k in keys])
    direction = np.where((part == "membrane")[:, None], radial, model.axis_dir)
    bias = np.array([DETECTION_BIAS_PX["marker" if k.startswith("marker:") else "corner"] for k in keys])
    shift = detection_bias_shift(ref.cov, ref.n_obs, ref.sigma0_px, direction, bias)
    dv = [response({k: shift[key_index[k]] for k in corner_points if part[key_index[k]] == g})
          for g in ("membrane", "pedestal", "cap")]
    return float(np.sqrt(np.sum(np.square(dv))))


def _marker_sigma_check(centres: dict[str, np.ndarray], centre_sig: dict[str, np.ndarray],
                        layout: TargetLayout) -> ScaleCheck:
    """The rigid pedestal and cap rings' scatter about their circles against their σ
    (recon/uncertainty.py), pooled over both rings."""
    checks = []
    for ring in (layout.pedestal, layout.cap):
        keys = [marker_key(i) for i in ring.ids if marker_key(i) in centres]
        if keys:
            checks.append(ring_circle_check(np.array([centres[k] for k in keys]),
                                            np.array([centre_sig[k] for k in keys])))
    return pooled(checks)


def reconstruct(detections: list[ImageDetections], camera: CameraModel, layout: TargetLayout,
                rig: RigGeometry, options: ReconOptions = ReconOptions(),
                progress=None) -> Reconstruction:
    say = progress or (lambda msg: None)
    u_rig = rig.cell.parameter_sigma()      # the rig file's stated standard uncertainties
    timings: dict[str, float] = {}
    warnings: list[str] = []
    t0 = time.perf_counter()
    bundle = adjust(camera, detections, layout, rig.cell)
    timings["bundle"] = time.perf_counter() - t0
    n_ok = sum(p is not None for p in bundle.poses)
    say(f"poses: {n_ok}/{len(detections)} images oriented, RMS {bundle.rms_px:.3f} px")
    if n_ok < 3:
        raise ReconstructionError(f"only {n_ok} image(s) could be oriented "
                                  f"({'; '.join(f'{i}: {r}' for i, r in bundle.dropped.items())})")
    warnings += list(bundle.warnings)

    t = time.perf_counter()
    corner_keys = [k for k in bundle.tie_points if k.count(":") == 2]
    if len(corner_keys) < 12:
        raise ReconstructionError(f"only {len(corner_keys)} cell-sticker corners measured: "
                                  "the cell's shape cannot be fitted (need ≥ 12)")
    wall_pts = np.array([bundle.tie_points[k] for k in corner_keys])
    cell, wall_res, cell_report = fit_cell_quadric(wall_pts, rig.cell)
    timings["cell"] = time.perf_counter() - t
    say(f"cell: radius {np.sqrt(cell.C):.3f} mm at its centre, tilt {cell.tilt_deg:.3f}°, "
        f"fit RMS {1000 * float(np.sqrt(np.mean(wall_res ** 2))):.1f} µm")

    t = time.perf_counter()
    ns = RefractiveIndices.from_nominal(rig.cell)
    keys, img, pid, uv = water_observations(detections, bundle.poses, layout)
    if not keys:
        raise ReconstructionError("no membrane, pedestal or cap targets were seen in the oriented images")
    origins, dirs = sighting_rays(camera, bundle.poses, img, uv)
    p_in, d_w, valid = trace_into_water(origins, dirs, cell, ns.n_air, ns.n_acrylic, ns.n_water)
    if not valid.all():
        warnings.append(f"{int((~valid).sum())} water sightings miss the cell wall model: dropped")
    img, pid, uv, p_in, d_w, origins = (x[valid] for x in (img, pid, uv, p_in, d_w, origins))
    # unweighted Eq. 28 is the starting point; the refinement below weights by image error
    tri = ray_distance_triangulate(p_in, d_w, pid, len(keys), min_rays=options.min_rays)
    timings["triangulate"] = time.perf_counter() - t
    X = tri.points
    sigma = np.full_like(X, np.nan)
    rms = np.full(len(keys), np.nan)
    wall = None
    if options.refine:
        t = time.perf_counter()
        poses = [p if p is not None else Pose(np.eye(3), np.zeros(3)) for p in bundle.poses]
        keep = np.isfinite(X).all(1)[pid]
        X = np.where(np.isfinite(X).all(1)[:, None], X, 0.0)
        start = None
        kinds = np.array([0 if k.startswith("corner:") else 1 for k in keys]) \
            if options.sigma_per_kind else None
        for round_ in range(2):
            prior = None
            if options.refine_cell and cell_report.get("param_cov") is not None:
                prior = (np.array(cell_report["params"]), np.array(cell_report["param_cov"]))
            ref = refine_through_cell(X, img[keep], pid[keep], uv[keep],
                                      camera, poses, cell, ns, min_rays=options.min_rays,
                                      fit_cell=prior is not None, cell_prior=prior,
                                      z_ref_mm=cell_report.get("z_ref_mm"), start=start,
                                      groups=kinds)
            if round_ == 1:
                break
            # reject sightings far off their point's reprojection (partly hidden or grazing
            # targets), then refine again from the first solution (its linearisation, less the
            # rejected rows, is the second round's first; unresolved points stay as they were)
            res = np.linalg.norm(ref.residuals_px, axis=1)
            sigma0 = float(np.nanmedian(res)) * 1.4826 if np.isfinite(res).any() else 0.0
            bad = np.isfinite(res) & (res > max(options.outlier_sigma * sigma0, options.outlier_floor_px))
            idx = np.flatnonzero(keep)
            keep[idx[bad]] = False
            X = ref.linearisation.points if prior is None else np.where(
                np.isfinite(ref.points).all(1)[:, None], ref.points, 0.0)
            start = ref.linearisation.rows(~bad) if prior is None else None
            if not bad.any():
                break
        n_rejected = int(np.flatnonzero(~keep).size)
        if options.refine_cell:
            cell = ref.cell
        good = np.isfinite(ref.points).all(1)
        X = np.where(good[:, None], ref.points, np.nan)
        sigma, rms = ref.sigma, ref.rms_px
        sens = rig_sensitivities(ref.points, img[keep], pid[keep], uv[keep], camera, poses, cell,
                                 ns, ref.report["sigma_px_used"],
                                 base=None if options.refine_cell else ref.linearisation)
        wall = sens.wall
        # a point whose own sightings disagree more than its kind's σ0 says gets its own factor
        # (never below 1): few-ray points near a shear band were 7× their pooled σ
        sigma = sigma * point_sigma_factor(rms, ref.n_obs, ref.sigma0_px)[:, None]
        timings["refine"] = time.perf_counter() - t
        say(f"refined through the cell; {n_rejected} sightings rejected as outliers")
    unresolved: dict[str, str] = {}
    for k, key in enumerate(keys):
        if not np.isfinite(X[k]).all():
            unresolved[key] = str(tri.reason[k]) if tri.reason[k] else "not resolved"
        elif np.isfinite(rms[k]) and rms[k] > options.max_point_rms_px:
            unresolved[key] = f"sightings disagree (RMS {rms[k]:.2f} px)"
    n_rays = np.bincount(pid, minlength=len(keys))
    points = {key: X[k] for k, key in enumerate(keys) if key not in unresolved}
    key_index = {key: k for k, key in enumerate(keys)}
    sig = {k: sigma[key_index[k]] for k in points}
    centres, centre_sig = marker_centres_from_corners(points, sig)
    sigma_check = _marker_sigma_check(centres, centre_sig, layout)
    if np.isfinite(sigma_check.factor) and sigma_check.factor > 1.0:
        # errors consistent across views, which the triangulation's residuals cannot show:
        # scale every marker corner in water (and the centres) by what the rigid rings show
        f = sigma_check.factor
        sig = {k: (v * f if k.startswith("marker:") else v) for k, v in sig.items()}
        centre_sig = {k: v * f for k, v in centre_sig.items()}
    corner_points = dict(points)
    points.update(centres)
    sig.update(centre_sig)
    per_rig_point: dict[str, dict[str, np.ndarray]] = {}
    if options.refine:
        for name, dX in sens.point_shift.items():
            d = {k: dX[key_index[k]] for k in corner_points}
            for base in centres:
                d[base] = np.mean([d[f"{base}:{c}"] for c in range(4)], axis=0)
            per_rig_point[name] = d
    if np.isfinite(sigma_check.factor):
        say(f"marker σ check on the rigid rings: scatter {1000 * sigma_check.observed_mm:.1f} µm "
            f"vs {1000 * sigma_check.predicted_mm:.1f} µm predicted (factor {sigma_check.factor:.2f}"
            f"{', applied' if sigma_check.factor > 1 else ''})")
    say(f"targets: {len(points) - len(centres)} corners resolved ({len(centres)} whole markers), "
        f"{len(unresolved)} unresolved")

    t = time.perf_counter()
    model, surf = fit_surface(points, layout, rig.specimen, use_membrane_markers=False, sigma=sig,
                              shear_band="auto" if options.find_shear_band else None)
    timings["surface"] = time.perf_counter() - t
    warnings += list(surf.warnings)
    band_points: dict[str, np.ndarray] = {}
    band_sigma: dict[str, np.ndarray] = {}
    for k in surf.in_band:
        if k in points:
            # kept apart: 2–30 µm off where the rest are ~2 µm (not for positions or the
            # volume), near enough for strain maps across the band (a slip of ~1 mm)
            band_points[k] = points.pop(k)
            band_sigma[k] = sig.pop(k, np.full(3, np.nan))
            corner_points.pop(k, None)
            unresolved[k] = "inside the shear band (sheared sheet: not a material point's image)"
    # the pedestal and cap are rigid parts of known size: a refractive index or wall thickness
    # that is wrong scales the water side of the reconstruction and shows here first
    nominal_r = rig.specimen.ring_radius_mm
    for name, face in (("pedestal", model.bottom), ("cap", model.top)):
        if face.measured and abs(face.ring_radius_mm - nominal_r) > options.ring_radius_tol_mm:
            dr = face.ring_radius_mm - nominal_r
            warnings.append(
                f"ring_radius: the {name} ring measures {face.ring_radius_mm:.3f} mm in radius "
                f"against {nominal_r:.3f} mm nominal ({1000 * dr:+.0f} µm: a scale error of this "
                f"size is ≈ {200 * dr / nominal_r:+.2f} % of the volume): check n_water, n_acrylic "
                "and wall_mm in the rig file, and the platens' measured diameter (the volume is "
                "not trustworthy)")
            say("WARNING: " + warnings[-1])

    # volume uncertainty: the points' (propagated in fit_surface) and the surface model's
    # sampling error (which points were measured)
    vol_sigma_points = surf.volume_points_sigma_mm3
    vol_sigma_model = surf.volume_jackknife_sigma_mm3
    vol_sigma_rig = vol_sigma_det = float("nan")
    per_unit: dict[str, float] = {}
    if options.refine:
        t = time.perf_counter()
        response = surf.volume_change
        for name, dX in sens.point_shift.items():          # linear: dV/dp = ∂V/∂X · dX/dp
            per_unit[name] = response({k: dX[key_index[k]] for k in corner_points})
        vol_sigma_rig = float(np.sqrt(sum((per_unit[k] * u_rig[k]) ** 2 for k in per_unit)))
        if abs(wall.wall_mm - wall.nominal_mm) > max(options.wall_tol_mm, 5 * wall.sigma_mm):
            dv = per_unit["wall_mm"] * (wall.wall_mm - wall.nominal_mm)
            warnings.append(
                f"wall_thickness: the water sightings fit a cell wall of {wall.wall_mm:.2f} ± "
                f"{wall.sigma_mm:.2f} mm best, the rig file says wall_mm = {wall.nominal_mm:.2f} mm "
                f"(a wall that far off moves the volume by {100 * dv / surf.soil_volume_mm3:+.2f} %): "
                "check [cell] wall_mm (the volume is not trustworthy)")
            say("WARNING: " + warnings[-1])
        vol_sigma_det = _detector_volume_sigma(response, corner_points, keys, key_index, ref,
                                               model, layout)
        timings["volume_sigma"] = time.perf_counter() - t
    parts = [vol_sigma_points, vol_sigma_model, vol_sigma_rig, vol_sigma_det]
    vol_sigma = float(np.sqrt(np.nansum(np.square(parts)))) if np.isfinite(parts).any() else float("nan")
    say(f"soil volume {surf.soil_volume_mm3:.1f} ± {vol_sigma:.1f} mm³ (points {vol_sigma_points:.1f}, "
        f"surface sampling {vol_sigma_model:.1f}, rig file {vol_sigma_rig:.1f}, detector bias "
        f"{vol_sigma_det:.1f})")
    per_rig_point = {n: {k: d[k] for k in points} for n, d in per_rig_point.items()}
    sigma_rig = {k: np.sqrt(sum((d[k] * u_rig[n]) ** 2 for n, d in per_rig_point.items()))
                 for k in points} if per_rig_point else {}
    return Reconstruction(
        bundle=bundle, cell=cell, cell_report=cell_report, points=points,
        sigma=sig, point_per_rig_unit=per_rig_point,
        sigma_rig=sigma_rig, band_points=band_points, band_sigma=band_sigma,
        n_rays={k: int(n_rays[key_index[k]]) for k in keys},
        point_rms_px={k: float(rms[key_index[k]]) for k in points if k in key_index},
        unresolved=unresolved, surface_model=model, surface=surf, volume_sigma_mm3=vol_sigma,
        volume_sigma_points_mm3=vol_sigma_points, volume_sigma_model_mm3=vol_sigma_model,
        volume_sigma_rig_mm3=vol_sigma_rig, volume_sigma_detector_mm3=vol_sigma_det,
        volume_per_rig_unit=per_unit,
        marker_sigma_check=sigma_check, wall_check=wall,
        timings_s=timings, warnings=warnings)
