"""Seconds per rendered image at full, half and quarter resolution (2 worker processes).

    ./run bench            (all benchmarks)      or
    .venv/bin/python tests/benchmarks/bench_render.py [--full-images 1] [--images 3]

Each figure is the median over several stations of one photo set (the scene is built once per
set, as in a real capture). Targets on a 2-core machine: ≤ 10 s per half-resolution image,
≤ 3 s per quarter-resolution image.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from tests.fakes.render import render_view, scene_of  # noqa: E402
from tests.fakes.world import default_world  # noqa: E402

TARGET_S = {1.0: None, 0.5: 10.0, 0.25: 3.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--images", type=int, default=3, help="images per scale (half, quarter)")
    ap.add_argument("--full-images", type=int, default=1, help="images at full resolution")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--layout", default="charuco", choices=["charuco", "aruco"])
    args = ap.parse_args()
    world = default_world(layout=args.layout)
    scene = scene_of(world)
    print(f"render benchmark: {os.cpu_count()} cores, {args.workers} workers, layout {args.layout}")
    for scale in (0.25, 0.5, 1.0):
        n = args.full_images if scale == 1.0 else args.images
        times = []
        for k in range(n):
            st = world.stations[(5 * k + 2) % len(world.stations)]
            pose = world.camera_pose(st.camera, st.azimuth_deg)
            t0 = time.perf_counter()
            img = render_view(world, pose, scale, workers=args.workers, scene=scene)
            times.append(time.perf_counter() - t0)
        med = float(np.median(times))
        mpx = img.size / 1e6
        target = TARGET_S[scale]
        verdict = "" if target is None else f"  target ≤ {target:.0f} s: {'met' if med <= target else 'NOT met'} ({med / target:.2f} × target)"
        print(f"  scale {scale:<4} {img.shape[1]}×{img.shape[0]} ({mpx:.1f} Mpx): "
              f"median {med:.2f} s/image over {n}  ({1e6 * med / img.size:.2f} µs/px){verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
