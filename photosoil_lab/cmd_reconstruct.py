"""``photosoil reconstruct SET_DIR``: a photo set → poses, cell, 3D targets, soil volume.

Writes ``result.json`` (poses, cell, 3D points with uncertainty keyed ``marker:<id>`` /
``corner:<id>``, volume with uncertainty, diagnostics) and ``soil.ply`` (closed mesh) into
``--out`` (default: the set's folder). Exit 2 with a message on unusable input.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def add_parser(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct a photo set: soil volume and 3D targets",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("set_dir", type=Path, help="folder of the photo set's images")
    p.add_argument("--camera", type=Path, required=True, help="camera file (photosoil calibrate)")
    p.add_argument("--targets", type=Path, required=True, help="target-layout TOML (config/targets.*.toml)")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig geometry TOML with [cell] and [specimen] (config/rig.geometry.sim.toml)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: SET_DIR)")
    p.add_argument("--workers", type=int, default=2, help="processes for decoding + detection")
    p.add_argument("--no-refine", action="store_true", help="stop at ray-distance triangulation (Eq. 28)")
    p.set_defaults(func=run)


def _pose_json(pose):
    return None if pose is None else {"R": pose.R, "t": pose.t, "centre": pose.centre}


def result_json(rec, reads, camera, elapsed: dict) -> dict:
    s = rec.surface
    b = rec.bundle
    c = rec.cell
    return {
        "format": "photosoil-reconstruction/1",
        "images": [{"file": r.path, "pose": _pose_json(b.poses[i]) if r.detections else None,
                    "rms_px": b.image_rms_px.get(i), "dropped": b.dropped.get(i, r.error)}
                   for i, r in enumerate(reads)],
        "camera": {k: getattr(camera, k) for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                   "k1", "k2", "p1", "p2", "k3")},
        "cell": {"A": c.A, "B": c.B, "C": c.C, "centre": c.centre, "R": c.R, "wall_mm": c.wall_mm,
                 "tilt_deg": c.tilt_deg, "report": {k: v for k, v in rec.cell_report.items()
                                                     if not isinstance(v, np.ndarray) or v.size < 200}},
        "points": {k: {"xyz": p, "sigma": rec.sigma[k], "sigma_rig": rec.sigma_rig.get(k),
                       "per_rig_unit": {n: d[k] for n, d in rec.point_per_rig_unit.items()},
                       "n_rays": rec.n_rays.get(k), "rms_px": rec.point_rms_px.get(k)}
                   for k, p in rec.points.items()},
        "points_sigma_scope": "sigma: the measurement's standard uncertainty (mm per axis) from "
                              "the adjustment; sigma_rig: the shift at the rig file's stated "
                              "*_sigma of wall_mm and the indices, common to every point and every "
                              "set of one test (per_rig_unit: mm per mm of wall, per unit of "
                              "index): for one point on its own the two combine as "
                              "√(sigma² + sigma_rig²); across points the rig part is one shared "
                              "error, not independent ones",
        "points_in_shear_band": {k: {"xyz": p, "sigma": rec.band_sigma.get(k),
                                     "n_rays": rec.n_rays.get(k)}
                                 for k, p in rec.band_points.items()},
        "points_in_shear_band_scope": "board corners within the shear band's half width: left "
                                      "out of points and the volume (crossings of edges the band "
                                      "kinks: off by several µm the same way in every view; also "
                                      "listed in unresolved), kept for strain maps across the band",
        "unresolved": rec.unresolved,
        "volume": {"soil_mm3": s.soil_volume_mm3, "sigma_mm3": rec.volume_sigma_mm3,
                   "sigma_points_mm3": rec.volume_sigma_points_mm3,
                   "sigma_model_mm3": rec.volume_sigma_model_mm3,
                   "sigma_rig_mm3": rec.volume_sigma_rig_mm3,
                   "sigma_detector_mm3": rec.volume_sigma_detector_mm3,
                   "per_rig_unit_mm3": rec.volume_per_rig_unit,
                   "sigma_scope": "√(points² + model² + rig² + detector²): points = the targets' "
                                  "measurement uncertainty propagated through the surface fit; "
                                  "model = the surface's sampling error (grouped jackknife over "
                                  "the membrane targets: a bulge or shear band the rows do not "
                                  "resolve); rig = the rig file's wall_mm, n_acrylic, n_water, n_air to "
                                  "their stated *_sigma (per_rig_unit_mm3: dV per mm of wall, per "
                                  "unit of index; common to every set of one test); detector = a "
                                  "detection bias shared by all targets of a kind",
                   "fourier_order": s.fourier_order,
                   "faceted_mm3": s.faceted_volume_mm3},
        "sections": {"z_mm": s.section_z_mm, "area_mm2": s.section_area_mm2},
        "specimen": {"axis_point": s.axis_point, "axis_dir": s.axis_dir,
                     "z_bottom_mm": s.z_bottom_mm, "z_top_mm": s.z_top_mm},
        "diagnostics": {"bundle_rms_px": b.rms_px, "excluded_refracted": b.excluded_refracted,
                        "wall_check": None if rec.wall_check is None else rec.wall_check._asdict(),
                        "marker_sigma_check": {
                            "factor": rec.marker_sigma_check.factor, "n": rec.marker_sigma_check.n,
                            "observed_mm": rec.marker_sigma_check.observed_mm,
                            "predicted_mm": rec.marker_sigma_check.predicted_mm,
                            "applied": bool(rec.marker_sigma_check.factor > 1),
                            "about": "pedestal/cap ring scatter about their circles vs the "
                                     "points' σ; when > 1 every marker corner's σ in water was "
                                     "multiplied by it"},
                        "surface_fit_rms_mm": s.fit_rms_mm, "timings_s": {**elapsed, **rec.timings_s},
                        "warnings": rec.warnings},
    }


def run(args) -> int:
    from photosoil_lab.cmd_calibrate import check_camera_size, read_camera_file
    from photosoil_lab.config import load_config
    from recon.io import PhotoSetError, detect_photo_set, list_images, write_json, write_mesh
    from recon.pipeline import ReconOptions, ReconstructionError, reconstruct
    from recon.rig import RigGeometry
    from recon.surface import soil_mesh
    from recon.targets import TargetLayout

    def fail(msg: str) -> int:
        print(f"photosoil reconstruct: {msg}", file=sys.stderr)
        return 2

    layout = load_config(args.targets, TargetLayout)
    rig = load_config(args.rig, RigGeometry) if args.rig else RigGeometry()
    camera, _ = read_camera_file(args.camera)
    try:
        paths = list_images(args.set_dir)
    except PhotoSetError as exc:
        return fail(str(exc))
    if len(paths) < 3:
        return fail(f"{args.set_dir}: {len(paths)} image(s); a photo set needs at least 3")
    out = args.out or args.set_dir
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def progress(done, total):
        print(f"\r  detecting {done}/{total}", end="", flush=True)

    reads = detect_photo_set(paths, layout, workers=args.workers, progress=progress)
    print()
    bad = [r for r in reads if r.detections is None]
    for r in bad:
        print(f"  warning: {r.error} (image left out)", file=sys.stderr)
    good = [r for r in reads if r.detections is not None]
    if len(good) < 3:
        return fail(f"only {len(good)} readable image(s)")
    d0 = good[0].detections
    try:
        check_camera_size(camera, d0.width, d0.height, str(args.camera))
    except ValueError as exc:
        return fail(str(exc))
    t_detect = time.perf_counter() - t0
    try:
        rec = reconstruct([r.detections for r in good], camera, layout, rig,
                          ReconOptions(refine=not args.no_refine), progress=lambda m: print("  " + m))
    except (ReconstructionError, ValueError) as exc:
        return fail(str(exc))
    write_json(out / "result.json", result_json(rec, good, camera, {"decode_detect": t_detect}))
    write_mesh(out / "soil.ply", soil_mesh(rec.surface_model))
    s = rec.surface
    print(f"soil volume {s.soil_volume_mm3:.1f} ± {rec.volume_sigma_mm3:.1f} mm³ (of which the rig "
          f"file's tolerances {rec.volume_sigma_rig_mm3:.1f}; faceted {s.faceted_volume_mm3:.1f}); "
          f"{len(rec.points)} targets, "
          f"{len(rec.unresolved)} unresolved; {time.perf_counter() - t0:.1f} s")
    print(f"wrote {out / 'result.json'} and {out / 'soil.ply'}")
    return 0
