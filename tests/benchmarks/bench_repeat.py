"""Reported uncertainties against the scatter over repeated noisy renders (issue 3, item 8).

    .venv/bin/python tests/benchmarks/bench_repeat.py [--scale 0.25] [--repeats 8] [--styles charuco,aruco]

One fixed geometry, K noise realisations: each view's reflectance of the sheared sand specimen
(``sheared_world(style, 6.0)``) is ray-traced once (cached in out/bench/repeat/<style>_<scale>/
refl/) and exposed K times with different sensor-noise seeds (``expose``: vignetting, blur, noise,
8-bit quantisation). Repeat 0 uses the seeds of ``render_photo_set``, i.e. bench_recon's set.
Each realisation is reconstructed as bench_recon.py ``evaluate`` does (PNG files, the product's
detection pool, the shipped configs, the simulated camera's own model). Printed per style:
- the volume's standard deviation over the K repeats against the mean reported σ of its points
  part (``volume_sigma_points_mm3``). Its model part (the surface's sampling error) is a fixed
  error of one geometry: repeats cannot show it; it is compared with the mean error instead;
- per point (marker corners ``marker:<id>:<k>`` and ChArUco corners ``corner:<id>``; marker
  centres are means of these and left out), the observed scatter over the repeats divided by the
  reported σ, per axis and in 3D, as median and RMS over the membrane and over the rigid
  pedestal/cap targets, beside what a correct σ would give with this K;
- each point's error against the truth split into its random part (scatter over repeats) and
  its fixed part (mean error over repeats, which still holds scatter/√K of noise), both less the
  part the rig file's own errors make (its wall and indices against the world's, through the
  reconstruction's dX/dp: common to every point and stated apart as ``sigma_rig``).
Results (and every point's numbers) go to out/bench/repeat/results.json, keyed by scale.
Truth is read by this script only.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
import zlib
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.stats import chi2  # noqa: E402

GROUPS = {"membrane": ("membrane",), "rings": ("pedestal", "cap")}


REPEAT_FORMAT = "2"   # what a cached repeat holds: 2 = point errors less the rig file's part


def product_stamp(style: str) -> str:
    """Hash of what decides a reconstruction here: recon/*.py and the two shipped configs. A cached
    repeat with another stamp is redone, so that K repeats never mix versions of the product."""
    h = hashlib.sha1(REPEAT_FORMAT.encode())
    for f in sorted((ROOT / "recon").glob("*.py")) + [ROOT / "config" / f"targets.{style}.toml",
                                                      ROOT / "config" / "rig.geometry.sim.toml"]:
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:12]


def world_stamp(world, scale: float) -> str:
    """Hash of the rendered geometry (the truth of a set at ``scale``) and the exposure settings:
    cached reflectances with another stamp are re-rendered."""
    from tests.fakes.truth import photo_set_truth
    t = photo_set_truth(world, [], scale)
    key = json.dumps([t["camera"], t["cell"], t["targets"], t["soil_volume_mm3"], repr(world.config.render)])
    return hashlib.sha1(key.encode()).hexdigest()[:12]


def noise_seed(base_seed: int, repeat: int) -> int:
    """Sensor-noise seed of one view in repeat ``repeat``; repeat 0 keeps the photo set's own."""
    return base_seed if repeat == 0 else zlib.crc32(f"{base_seed}:repeat:{repeat}".encode())


def reflectances(style: str, scale: float, cache: Path, displacement_mm: float = 6.0):
    """(world, [(station index, base seed, reflectance H×W float32)]) of every station, ray-traced
    once and cached one npz per view; writes the set's truth.json beside them."""
    from tests.fakes.render import image_seed, render_reflectance, scene_of
    from tests.fakes.truth import photo_set_truth
    from tests.fakes.world import sheared_world
    world = sheared_world(style, displacement_mm)
    rc = world.config.render
    camera = world.camera_model().scaled(scale)
    stamp, stamp_file = world_stamp(world, scale), cache / "refl" / "stamp.txt"
    if stamp_file.exists() and stamp_file.read_text() != stamp:
        print(f"  {style}: the world has changed since its reflectances were cached: re-rendering")
        shutil.rmtree(cache, ignore_errors=True)
    (cache / "refl").mkdir(parents=True, exist_ok=True)
    stamp_file.write_text(stamp)
    scene, views, images = None, [], []
    t0 = time.perf_counter()
    for n, st in enumerate(world.stations):
        pose = world.camera_pose(st.camera, st.azimuth_deg)
        path = cache / "refl" / f"st_{st.index:03d}.npz"
        if path.exists():
            refl = np.load(path)["reflectance"]
        else:
            scene = scene or scene_of(world)
            refl = render_reflectance(scene, camera, pose, rc.supersample, rc.workers)
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, reflectance=refl)
            os.replace(tmp, path)
            print(f"\r  {style}: reflectance {n + 1}/{len(world.stations)} "
                  f"({time.perf_counter() - t0:.0f} s)", end="", flush=True)
        views.append((st.index, image_seed(world, st.index), refl))
        images.append({"file": f"img_{st.index:03d}.png", "station": st.index, "camera": st.camera,
                       "azimuth_deg": st.azimuth_deg, "R": pose.R.tolist(), "t": pose.t.tolist()})
    if scene is not None:
        print()
    truth_path = cache / "truth.json"
    if not truth_path.exists():
        truth_path.write_text(json.dumps(photo_set_truth(world, images, scale), indent=1))
    return world, views


def reconstruct_repeat(world, views, repeat: int, work: Path, truth: dict) -> dict:
    """Expose every view with repeat ``repeat``'s seeds, reconstruct as ``evaluate`` does; the
    volume and its σ parts, and every truth-matched point's error and σ (mm)."""
    from photosoil_lab.config import load_config
    from recon.camera import CameraModel
    from recon.io import detect_photo_set, list_images
    from recon.pipeline import ReconOptions, reconstruct
    from recon.rig import RigGeometry
    from recon.targets import TargetLayout
    from tests.fakes.render import expose, write_image
    style = truth["layout"]["membrane_style"]
    layout = load_config(ROOT / "config" / f"targets.{style}.toml", TargetLayout)
    rig = load_config(ROOT / "config" / "rig.geometry.sim.toml", RigGeometry)
    camera = CameraModel(**truth["camera"])
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        for index, seed, refl in views:
            write_image(work / f"img_{index:03d}.png", expose(refl, world.config.render,
                                                              noise_seed(seed, repeat)), None)
        reads = detect_photo_set(list_images(work), layout, workers=2)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    good = [r for r in reads if r.detections is not None]
    rec = reconstruct([r.detections for r in good], camera, layout, rig, ReconOptions())
    from tests.benchmarks.bench_recon import rig_file_errors, rig_part
    rig_error = rig_file_errors(truth, rig)
    points = {}
    for k, p in rec.points.items():
        if k.count(":") != 2 and not k.startswith("corner:"):
            continue   # marker centres: the means of their corners
        base = k.rsplit(":", 1)[0] if k.count(":") == 2 else k
        t = truth["targets"].get(base)
        if t is None:
            continue
        q = np.array(t["corners"][int(k[-1])] if k.count(":") == 2 else t["point"])
        # the error less the rig file's part (common to all points, stated apart as sigma_rig),
        # as bench_recon judges it
        e = p - q - rig_part(rec, k, rig_error)
        points[k] = {"group": t["group"], "error_mm": e.tolist(), "error_raw_mm": (p - q).tolist(),
                     "sigma_mm": np.asarray(rec.sigma[k], float).tolist()}
    return {"repeat": repeat, "images_used": len(good) - len(rec.bundle.dropped),
            "volume_mm3": rec.surface.soil_volume_mm3, "volume_sigma_mm3": rec.volume_sigma_mm3,
            "volume_sigma_points_mm3": rec.volume_sigma_points_mm3,
            "volume_sigma_model_mm3": rec.volume_sigma_model_mm3,
            "marker_sigma_factor": float(rec.marker_sigma_check.factor),
            "bundle_rms_px": rec.bundle.rms_px, "warnings": list(rec.warnings), "points": points}


def ratio_interval(K: int, df: int | None = None) -> tuple[float, float, float]:
    """(median, 16 %, 84 %) of observed std / true σ from ``df`` (default K−1) degrees of freedom."""
    df = df or K - 1
    return tuple(float(np.sqrt(chi2.ppf(q, df) / df)) for q in (0.5, 0.16, 0.84))


def volume_summary(runs: list[dict], V_true: float) -> dict:
    V = np.array([r["volume_mm3"] for r in runs])
    K = len(V)
    sp = float(np.mean([r["volume_sigma_points_mm3"] for r in runs]))
    sm = float(np.mean([r["volume_sigma_model_mm3"] for r in runs]))
    st = float(np.mean([r["volume_sigma_mm3"] for r in runs]))
    scatter = float(V.std(ddof=1))
    _, lo, hi = ratio_interval(K)
    err = float(V.mean() - V_true)
    return {"K": K, "volume_true_mm3": V_true, "volumes_mm3": V.tolist(), "scatter_mm3": scatter,
            "scatter_68pct_mm3": [scatter / hi, scatter / lo],
            "sigma_points_mm3": sp, "sigma_model_mm3": sm, "sigma_mm3": st,
            "scatter_over_sigma_points": scatter / sp,
            "mean_error_mm3": err, "mean_error_se_mm3": scatter / np.sqrt(K),
            "mean_error_over_sigma": err / st, "mean_error_over_sigma_model": err / sm}


def point_table(runs: list[dict]) -> dict:
    """Per point resolved in every repeat: scatter (ddof 1), RMS reported σ, mean error (mm, xyz)."""
    common = set(runs[0]["points"]).intersection(*(r["points"] for r in runs[1:]))
    out = {}
    for k in sorted(common):
        E = np.array([r["points"][k]["error_mm"] for r in runs])
        S = np.array([r["points"][k]["sigma_mm"] for r in runs])
        # the pipeline scales marker corners' σ by the rigid rings' check factor when it is > 1
        f = np.array([max(r["marker_sigma_factor"], 1.0) if k.startswith("marker:") and
                      np.isfinite(r["marker_sigma_factor"]) else 1.0 for r in runs])
        S0 = S / f[:, None]
        out[k] = {"group": runs[0]["points"][k]["group"], "scatter_mm": E.std(0, ddof=1).tolist(),
                  "sigma_mm": np.sqrt(np.mean(S * S, 0)).tolist(),
                  "sigma_before_ring_factor_mm": np.sqrt(np.mean(S0 * S0, 0)).tolist(),
                  "mean_error_mm": E.mean(0).tolist(),
                  "rms_error_3d_mm": float(np.sqrt(np.mean((E * E).sum(1))))}
    return out


def group_summary(table: dict, groups: tuple[str, ...], K: int) -> dict | None:
    rows = [v for v in table.values() if v["group"] in groups]
    if not rows:
        return None
    s = np.array([v["scatter_mm"] for v in rows])
    sig = np.array([v["sigma_mm"] for v in rows])
    sig0 = np.array([v["sigma_before_ring_factor_mm"] for v in rows])
    m = np.array([v["mean_error_mm"] for v in rows])
    ok = np.isfinite(sig).all(1) & (sig > 0).all(1)
    s, sig, sig0, m = s[ok], sig[ok], sig0[ok], m[ok]
    axis = s / sig
    d3 = np.sqrt((s * s).sum(1) / (sig * sig).sum(1))
    s3, m3 = np.sqrt((s * s).sum(1)), np.sqrt((m * m).sum(1))
    fixed2 = np.mean(m3 ** 2 - s3 ** 2 / K)   # the mean error's own noise part removed
    return {"n": int(ok.sum()), "n_without_sigma": int((~ok).sum()),
            "axis_ratio_median": float(np.median(axis)),
            "axis_ratio_rms": float(np.sqrt(np.mean(axis ** 2))),
            "axis_ratio_rms_xyz": np.sqrt(np.mean(axis ** 2, 0)).tolist(),
            "axis_ratio_rms_before_ring_factor": float(np.sqrt(np.mean((s / sig0) ** 2))),
            "ratio_3d_median": float(np.median(d3)), "ratio_3d_rms": float(np.sqrt(np.mean(d3 ** 2))),
            "sigma_3d_rms_mm": float(np.sqrt(np.mean((sig * sig).sum(1)))),
            "random_3d_rms_mm": float(np.sqrt(np.mean(s3 ** 2))),
            "fixed_3d_rms_mm": float(np.sqrt(np.mean(m3 ** 2))),
            "fixed_3d_rms_noise_removed_mm": float(np.sqrt(max(fixed2, 0.0))),
            "fixed_over_sigma_rms": float(np.sqrt(np.mean((m / sig) ** 2))),
            "total_over_sigma_rms": float(np.sqrt(np.mean((m / sig) ** 2 + (K - 1) / K * axis ** 2)))}


def report(style: str, vol: dict, groups: dict, K: int) -> None:
    um = 1000.0
    V = vol["volume_true_mm3"]
    med1, lo1, hi1 = ratio_interval(K)
    med3, lo3, hi3 = ratio_interval(K, 3 * (K - 1))
    print(f"\n{style}: {K} noise realisations of one geometry")
    print(f"  volume scatter {vol['scatter_mm3']:.1f} mm³ ({100 * vol['scatter_mm3'] / V:.4f} %; "
          f"the true noise σ {vol['scatter_68pct_mm3'][0]:.1f}–{vol['scatter_68pct_mm3'][1]:.1f} at 68 %) "
          f"vs reported σ_points "
          f"{vol['sigma_points_mm3']:.1f} mm³: ratio {vol['scatter_over_sigma_points']:.2f} "
          f"(K={K}: the scatter itself is uncertain by −{100 * (1 - lo1):.0f}/+{100 * (hi1 - 1):.0f} %)")
    print(f"  mean volume error {vol['mean_error_mm3']:+.1f} ± {vol['mean_error_se_mm3']:.1f} mm³ "
          f"({100 * vol['mean_error_mm3'] / V:+.4f} %) vs reported σ {vol['sigma_mm3']:.1f} mm³ "
          f"(model part {vol['sigma_model_mm3']:.1f}: the surface's sampling error, fixed for one geometry "
          f"and one set of points, so repeats do not show it): error/σ {vol['mean_error_over_sigma']:+.2f}")
    print(f"  point scatter / reported σ — a correct σ gives per axis median {med1:.2f} (68 % of points "
          f"{lo1:.2f}–{hi1:.2f}), RMS 1.00; in 3D median {med3:.2f} ({lo3:.2f}–{hi3:.2f})")
    for name, g in groups.items():
        if g is None:
            continue
        x, y, z = g["axis_ratio_rms_xyz"]
        print(f"    {name:8} n={g['n']:4}  per axis median {g['axis_ratio_median']:.2f} RMS "
              f"{g['axis_ratio_rms']:.2f} (x {x:.2f} y {y:.2f} z {z:.2f});  3D median "
              f"{g['ratio_3d_median']:.2f} RMS {g['ratio_3d_rms']:.2f};  per axis RMS before the "
              f"ring factor {g['axis_ratio_rms_before_ring_factor']:.2f}")
    print("  error vs truth, 3D RMS over points: random (scatter) | fixed (mean over repeats; with "
          "its noise part removed) | reported σ;  RMS of fixed/σ (≈ 1/√K = "
          f"{1 / np.sqrt(K):.2f} if no bias), of error/σ (1 if σ covers it)")
    for name, g in groups.items():
        if g is None:
            continue
        print(f"    {name:8} {um * g['random_3d_rms_mm']:6.1f} µm | {um * g['fixed_3d_rms_mm']:6.1f} µm "
              f"({um * g['fixed_3d_rms_noise_removed_mm']:.1f}) | σ {um * g['sigma_3d_rms_mm']:6.1f} µm;  "
              f"fixed/σ {g['fixed_over_sigma_rms']:.2f}, error/σ {g['total_over_sigma_rms']:.2f}")
    if any(g and g["axis_ratio_rms"] < 0.5 and 0.5 < g["total_over_sigma_rms"] < 2 for g in groups.values()):
        print("  (scatter ≪ σ but error ≈ σ: the points' σ, scaled by the sightings' residuals, also "
              "holds errors fixed for one geometry, e.g. each sighting's detection bias; repeats show "
              "only the noise share)")


def in_and_out(runs: list[dict]) -> dict[str, dict]:
    """Points resolved in some repeats only: mean volume with them minus without them (mm³). The
    surface's sampling error changes with the set of points, so these move the volume too."""
    out = {}
    for k in sorted(set().union(*(r["points"] for r in runs))):
        has = np.array([k in r["points"] for r in runs])
        if 0 < has.sum() < len(runs):
            V = np.array([r["volume_mm3"] for r in runs])
            out[k] = {"repeats_with": int(has.sum()), "dV_mm3": float(V[has].mean() - V[~has].mean())}
    return out


def summarise(style: str, runs: list[dict], truth: dict, K: int) -> dict:
    """Print one style's comparison; the entry for results.json."""
    vol = volume_summary(runs, truth["soil_volume_mm3"])
    table = point_table(runs)
    groups = {name: group_summary(table, g, K) for name, g in GROUPS.items()}
    report(style, vol, groups, K)
    f = [r["marker_sigma_factor"] for r in runs]
    print(f"  ring check factor on marker corners' σ (applied when > 1): {min(f):.2f}–{max(f):.2f}")
    partial = in_and_out(runs)
    if partial:
        worst = sorted(partial.items(), key=lambda kv: -abs(kv[1]["dV_mm3"]))[:4]
        print(f"  {len(partial)} points resolved in some repeats only (left out above); the volume with "
              "them − without: " + ", ".join(f"{k} ({v['repeats_with']}/{K}) {v['dV_mm3']:+.1f} mm³"
                                           for k, v in worst))
    return {"volume": vol, "groups": groups, "points_in_some_repeats": partial,
            "marker_sigma_factor": f, "bundle_rms_px": [r["bundle_rms_px"] for r in runs],
            "warnings": sorted({w for r in runs for w in r["warnings"]}), "points": table}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--repeats", type=int, default=8, help="noise realisations K (≥ 2)")
    ap.add_argument("--styles", default="charuco,aruco")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "repeat")
    args = ap.parse_args()
    if args.repeats < 2:
        ap.error("--repeats: need at least 2 realisations for a scatter")
    K = args.repeats
    results = {"repeats": K, "styles": {}}
    print(f"repeatability benchmark: scale {args.scale}, {K} noise realisations per style "
          "(reported σ vs observed scatter; within a factor of 2 is issue 3's requirement)")
    for style in args.styles.split(","):
        cache = args.out / f"{style}_{args.scale}"
        stamp = product_stamp(style)
        paths = [cache / f"run_{k:02d}.json" for k in range(K)]
        cached = [json.loads(p.read_text()) if p.exists() else None for p in paths]
        cached = [c if c is not None and c.get("product_stamp") == stamp else None for c in cached]
        world, views = reflectances(style, args.scale, cache)   # the world's stamp checked
        truth = json.loads((cache / "truth.json").read_text())
        runs = []
        for k, path in enumerate(paths):
            if cached[k] is not None and path.exists():
                runs.append(cached[k])
                continue
            t0 = time.perf_counter()
            r = reconstruct_repeat(world, views, k, cache / "work", truth)
            r["product_stamp"] = stamp
            path.write_text(json.dumps(r))
            runs.append(r)
            err_pct = 100 * (r["volume_mm3"] / truth["soil_volume_mm3"] - 1)
            print(f"  {style}: repeat {k + 1}/{K}: volume {err_pct:+.4f} %, "
                  f"{r['images_used']} images, {len(r['points'])} points "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        entry = summarise(style, runs, truth, K)
        if product_stamp(style) != stamp:
            print(f"  WARNING: recon/ or the configs changed during the run: rerun ({style})")
        results["styles"][style] = {"product_stamp": stamp, **entry}
    # one entry per scale and style: a run of another scale or style keeps the ones saved before
    path = args.out / "results.json"
    saved = json.loads(path.read_text()) if path.exists() else {}
    entry = saved.get(f"scale_{args.scale}", {})
    if entry.get("repeats") == K:
        results["styles"] = {**entry["styles"], **results["styles"]}
    saved[f"scale_{args.scale}"] = results
    path.write_text(json.dumps(saved, indent=1))
    print(f"\nresults: {path} [scale_{args.scale}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
