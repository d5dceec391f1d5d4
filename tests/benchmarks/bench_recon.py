"""Reconstruction accuracy and speed on rendered photo sets, judged against their truth.

    ./run bench                       (all benchmarks; renders the sets it needs into out/bench)
    .venv/bin/python tests/benchmarks/bench_recon.py [--scale 0.5] [--sets charuco,aruco] [SET_DIR ...]

For each set: volume error vs the simulation's true soil volume and the reported σ, the 3D RMS
error of the membrane targets (corners of a ChArUco sheet or of ArUco markers) and of the
pedestal/cap marker corners, and the time of decode + detection and of everything after it.
The camera model given to the reconstruction is the simulated camera's own (calibration is
benchmarked apart), the configs are the shipped ones (``evaluate`` also takes a scenario's own
layout and rig files: see bench_scenarios.py). Truth is read by this script only.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def render_set(style: str, scale: float, out: Path, displacement_mm: float = 6.0,
               jpeg: bool = False) -> Path:
    from tests.fakes.render import render_photo_set
    from tests.fakes.world import sheared_world
    if (out / "truth.json").exists():
        return out
    world = sheared_world(style, displacement_mm)
    print(f"rendering {style} set at scale {scale} into {out} ...", flush=True)
    render_photo_set(world, out, scale=scale, jpeg=jpeg,
                     progress=lambda i, n, s: print(f"\r  {i}/{n}", end="", flush=True))
    print()
    return out


def _config(value, default: Path, cls):
    """A config object: given as one, as a TOML path, or (None) the shipped ``default`` file."""
    from photosoil_lab.config import load_config
    if value is None or isinstance(value, (str, Path)):
        return load_config(Path(value) if value is not None else default, cls)
    if not isinstance(value, cls):
        raise TypeError(f"expected a {cls.__name__} or the path of its TOML file, got {value!r}")
    return value


def rig_file_errors(truth: dict, rig) -> dict[str, float]:
    """The rig file's wall (mm) and indices less the world's (``truth.json``): the reconstruction
    used the rig file's, so each point is off by Σ_p dX/dp · (p_rig − p_true) from them, an
    error common to all points and stated apart (``Reconstruction.sigma_rig``)."""
    tc = truth["cell"]
    return {"wall_mm": rig.cell.wall_mm - (np.sqrt(tc["outer"]["C"]) - np.sqrt(tc["inner"]["C"])),
            **{n: getattr(rig.cell, n) - tc[n] for n in ("n_air", "n_acrylic", "n_water")}}


def rig_part(rec, key: str, rig_error: dict[str, float]) -> np.ndarray:
    """The part (3,) mm of point ``key``'s error that the rig file's errors make, through the
    reconstruction's own dX/dp (checked against whole reconstructions with the rig file changed:
    test_end_to_end_recon; against re-rendered walls and water: scenarios steel_*, water_index_*)."""
    return sum((rig_error[n] * d[key] for n, d in rec.point_per_rig_unit.items() if key in d),
               np.zeros(3))


def evaluate(set_dir: Path, options=None, layout=None, rig=None, camera=None) -> dict:
    """Reconstruct one rendered set and judge it against its truth.json.

    ``layout`` / ``rig``: the target layout and nominal rig geometry the product is given — a
    ``TargetLayout`` / ``RigGeometry``, the path of its TOML file, or None for the shipped
    ``config/targets.<style>.toml`` and ``config/rig.geometry.sim.toml``. ``camera``: a
    ``CameraModel`` (default: the simulated camera's own, from the truth). Only this function
    reads the truth; the product sees the images and these three configs."""
    from recon.camera import CameraModel
    from recon.io import detect_photo_set, list_images
    from recon.pipeline import ReconOptions, reconstruct
    from recon.rig import RigGeometry
    from recon.targets import TargetLayout

    truth = json.loads((set_dir / "truth.json").read_text())
    style = truth["layout"]["membrane_style"]
    layout = _config(layout, ROOT / "config" / f"targets.{style}.toml", TargetLayout)
    rig = _config(rig, ROOT / "config" / "rig.geometry.sim.toml", RigGeometry)
    camera = camera or CameraModel(**truth["camera"])
    t0 = time.perf_counter()
    reads = detect_photo_set(list_images(set_dir), layout, workers=2)
    t_detect = time.perf_counter() - t0
    good = [r for r in reads if r.detections is not None]
    t1 = time.perf_counter()
    rec = reconstruct([r.detections for r in good], camera, layout, rig, options or ReconOptions())
    t_after = time.perf_counter() - t1
    V = truth["soil_volume_mm3"]
    errs: dict[str, list] = {}
    z: dict[str, list] = {}
    z_raw: dict[str, list] = {}
    rig_error = rig_file_errors(truth, rig)
    for k, p in rec.points.items():
        base = k.rsplit(":", 1)[0] if k.count(":") == 2 else k
        t = truth["targets"].get(base)
        if t is None or (k.startswith("marker:") and k.count(":") == 1):
            continue
        q = np.array(t["corners"][int(k[-1])] if k.count(":") == 2 else t["point"])
        e = p - q
        errs.setdefault(t["group"], []).append(float(np.linalg.norm(e)))
        s = rec.sigma.get(k)
        if s is not None and np.isfinite(s).all() and (s > 0).all():
            e_rig = rig_part(rec, k, rig_error)
            z.setdefault(t["group"], []).extend(((e - e_rig) / s).tolist())
            z_raw.setdefault(t["group"], []).extend((e / s).tolist())
    dropped = {i: r.error for i, r in enumerate(reads) if r.detections is None}
    dropped.update({good[i].index: why for i, why in rec.bundle.dropped.items()})
    out = {"set": set_dir.name, "style": style, "images": len(reads),
           "images_used": len(reads) - len(dropped), "dropped": dropped,
           "volume_true_mm3": V, "volume_mm3": rec.surface.soil_volume_mm3,
           "volume_err_pct": 100 * (rec.surface.soil_volume_mm3 / V - 1),
           "volume_sigma_pct": 100 * rec.volume_sigma_mm3 / V,
           "volume_sigma_parts_pct": {k: 100 * getattr(rec, f"volume_sigma_{k}_mm3") / V
                                      for k in ("points", "model", "rig", "detector")},
           "volume_per_rig_unit_pct": {k: 100 * v / V for k, v in rec.volume_per_rig_unit.items()},
           "faceted_err_pct": 100 * (rec.surface.faceted_volume_mm3 / V - 1),
           "unresolved": len(rec.unresolved), "warnings": list(rec.warnings),
           "bundle_rms_px": rec.bundle.rms_px,
           # outer wall radius at the true cell's mid-height: the fitted quadric vs the truth
           "cell_radius_err_mm": float(rec.cell.radius_profile(np.array([truth["cell"]["origin"][2]]))[0]
                                       - np.sqrt(truth["cell"]["outer"]["C"])),
           "t_detect_s": t_detect, "t_after_s": t_after, "timings_s": dict(rec.timings_s)}
    for g, e in errs.items():
        e = np.array(e)
        out[f"{g}_n"] = len(e)
        out[f"{g}_rms_mm"] = float(np.sqrt(np.mean(e ** 2)))
        out[f"{g}_err_over_sigma"] = float(np.sqrt(np.mean(np.square(z.get(g, [np.nan])))))
        out[f"{g}_err_over_sigma_raw"] = float(np.sqrt(np.mean(np.square(z_raw.get(g, [np.nan])))))
    out["rig_error"] = rig_error
    # the part of the volume error the rig file's errors explain (its reported dV/dp)
    out["volume_err_rig_part_pct"] = 100 * sum(rig_error[n] * v for n, v in rec.volume_per_rig_unit.items()) / V
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("set_dirs", nargs="*", type=Path, help="existing rendered sets (default: render)")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--sets", default="charuco,aruco")
    ap.add_argument("--jpeg", action="store_true", help="render JPEG photos (the speed case: --scale 1 --jpeg)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench")
    ap.add_argument("--refine-cell", action="store_true", help="refine the cell jointly with the points")
    args = ap.parse_args()
    dirs = args.set_dirs or [render_set(s, args.scale, args.out / f"{s}_{args.scale}{'_jpeg' if args.jpeg else ''}",
                                        jpeg=args.jpeg) for s in args.sets.split(",")]
    print("reconstruction benchmark (requirements at half resolution: ChArUco RMS ≤ 0.010 mm and "
          "volume ≤ 0.02 %; ArUco RMS ≤ 0.030 mm and volume ≤ 0.05 %; σ consistent within 2×)")
    for d in dirs:
        from recon.pipeline import ReconOptions
        r = evaluate(d, ReconOptions(refine_cell=args.refine_cell))
        print(f"{r['set']} ({r['style']}, {r['images']} images): volume {r['volume_err_pct']:+.4f} % "
              f"(reported σ {r['volume_sigma_pct']:.4f} %; faceted {r['faceted_err_pct']:+.3f} %)")
        print("    σ parts %: " + ", ".join(f"{k} {v:.4f}" for k, v in r["volume_sigma_parts_pct"].items())
              + "; volume % per unit: " + ", ".join(f"{k} {v:+.2f}" for k, v in r["volume_per_rig_unit_pct"].items()))
        print(f"    the rig file's errors explain {r['volume_err_rig_part_pct']:+.4f} % of the volume ("
              + ", ".join(f"{k} {v:+.2g}" for k, v in r["rig_error"].items()) + ")")
        for g in ("membrane", "pedestal", "cap"):
            if f"{g}_n" in r:
                print(f"    {g:9} n={r[f'{g}_n']:4}  RMS {1000 * r[f'{g}_rms_mm']:.1f} µm  "
                      f"RMS(error/σ) {r[f'{g}_err_over_sigma']:.2f} (less the rig file's part; "
                      f"with it {r[f'{g}_err_over_sigma_raw']:.2f})")
        print(f"    time: decode+detect {r['t_detect_s']:.1f} s, after detection {r['t_after_s']:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
