"""Speed of a whole reconstruction against the floor measured in the same run.

    .venv/bin/python tests/benchmarks/bench_speed.py [SET_DIR] [--runs 3]

SET_DIR: a rendered photo set (default: the speed case, 48 full-resolution 4928×3264 JPEGs of
the sheared sand with a ChArUco sheet, out/bench/charuco_1.0_jpeg, rendered by bench_recon.py
--scale 1 --jpeg if missing). Each run measures the product between two floors (its
ratio is to their mean, so that a drift of the host's speed hits both alike), on one pool of 2
worker processes started (and warmed by a detection of two images) beforehand, as the service
keeps one for a whole test:
- floor: decode every image and detect its ArUco markers (OpenCV's detectMarkers, as the
  product calls it) — what no reconstruction can avoid;
- product: ``recon.io.detect_photo_set`` (decode, detect, sub-pixel markers and X-corners)
  then ``recon.pipeline.reconstruct`` (shipped configs, the truth camera).
Prints per run and the medians: floor, product total, its after-detection part, total / floor
(both the ratio of the medians and the median of each run's own ratio)
(issue 3: total ≤ 15 s, ≤ 1.5 × the floor, after detection ≤ 2 s on this 2-core machine), and
once, the product as ``photosoil reconstruct`` runs it: with a pool of its own, started cold.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _floor_one(args) -> int:
    path, layout = args
    import cv2
    from recon.detect import _layout_info
    from recon.io import read_gray
    from recon.markers import detect_markers_coarse
    cv2.setNumThreads(1)
    ids, _ = detect_markers_coarse(read_gray(path), _layout_info(layout).detector)
    return len(ids)


def floor_s(paths, layout, pool) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = sum(pool.map(_floor_one, [(p, layout) for p in paths], chunksize=1))
    return time.perf_counter() - t0, n


def product_s(paths, layout, rig, camera, pool=None) -> tuple[float, float, float]:
    from recon.io import detect_photo_set
    from recon.pipeline import reconstruct
    t0 = time.perf_counter()
    reads = detect_photo_set(paths, layout, workers=2, pool=pool)
    t1 = time.perf_counter()
    rec = reconstruct([r.detections for r in reads if r.detections is not None], camera, layout, rig)
    t2 = time.perf_counter()
    return t2 - t0, t2 - t1, rec.surface.soil_volume_mm3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("set_dir", nargs="?", type=Path, default=None)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    from photosoil_lab.config import load_config
    from recon.camera import CameraModel
    from recon.io import detect_photo_set, detection_pool, list_images
    from recon.rig import RigGeometry
    from recon.targets import TargetLayout
    set_dir = args.set_dir
    if set_dir is None:
        from tests.benchmarks.bench_recon import render_set
        set_dir = render_set("charuco", 1.0, ROOT / "out" / "bench" / "charuco_1.0_jpeg", jpeg=True)
    truth = json.loads((set_dir / "truth.json").read_text())
    style = truth["layout"]["membrane_style"]
    layout = load_config(ROOT / "config" / f"targets.{style}.toml", TargetLayout)
    rig = load_config(ROOT / "config" / "rig.geometry.sim.toml", RigGeometry)
    camera = CameraModel(**truth["camera"])
    paths = list_images(set_dir)
    print(f"{set_dir}: {len(paths)} images, {camera.width}×{camera.height}")
    floors, totals, afters = [], [], []
    with detection_pool(2) as pool:
        detect_photo_set(paths[:2], layout, pool=pool)          # start and warm the workers
        before, n = floor_s(paths, layout, pool)
        for run in range(args.runs):
            total, after, v = product_s(paths, layout, rig, camera, pool)
            behind, n = floor_s(paths, layout, pool)
            # the floors just before and just after: this host's speed drifts (up to 1.6× within
            # a minute); their mean is the floor at the product's time to first order
            f = 0.5 * (before + behind)
            floors.append(f), totals.append(total), afters.append(after)
            print(f"run {run + 1}: floor {before:.2f} s before, {behind:.2f} s after ({n} markers), "
                  f"product {total:.2f} s (after detection {after:.2f} s), ratio {total / f:.2f}; "
                  f"volume error {100 * (v / truth['soil_volume_mm3'] - 1):+.4f} %", flush=True)
            before = behind
    mf, mt, ma = (statistics.median(x) for x in (floors, totals, afters))
    mr = statistics.median(t / f for t, f in zip(totals, floors))
    print(f"median of {args.runs}: floor {mf:.2f} s, product {mt:.2f} s, after detection {ma:.2f} s, "
          f"ratio of the medians {mt / mf:.2f}, median of the runs' ratios {mr:.2f}  "
          f"(limits: 15 s, 1.5 ×, 2 s)")
    total, after, _ = product_s(paths, layout, rig, camera)
    print(f"cold (a pool of its own, as photosoil reconstruct): product {total:.2f} s "
          f"(after detection {after:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
