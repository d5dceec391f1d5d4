"""``photosoil demo``: the main job on the embedded defaults.

Until the acquisition service exists, it shears the simulated specimen to a displacement,
renders one photo set from every station and reports where it went and the true volume.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run a simulated test on the embedded defaults",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--scale", type=float, default=0.25,
                   help="image size as a fraction of the camera's 4928×3264 (default 0.25)")
    p.add_argument("--stations", type=int, default=None, help="render only the first N stations")
    p.add_argument("--displacement-mm", type=float, default=6.0,
                   help="axial displacement applied before the photo set (default 6 mm)")
    p.add_argument("--world", type=Path, default=None, help="world TOML (default: embedded)")
    p.add_argument("--targets", type=Path, default=None, help="target-layout TOML (default: embedded)")
    p.add_argument("--jpeg", action="store_true", help="write JPEG instead of PNG")
    p.set_defaults(func=run)


def run(args) -> int:
    from photosoil_lab.sim import simulated_world
    from tests.fakes.clock import SimClock
    from tests.fakes.render import render_photo_set

    if not 0 < args.scale <= 1:
        print(f"photosoil demo: --scale {args.scale}: expected 0 < scale ≤ 1", file=sys.stderr)
        return 2
    clock = SimClock(speed=None)
    world = simulated_world(args.world, args.targets, clock=clock)
    world.set_pressure_target("cell", 100.0)
    clock.advance(60.0)
    rate = 1.0  # mm/min, as in the paper's drained test
    world.set_platen_rate(rate)
    clock.advance(args.displacement_mm / rate * 60.0)
    world.set_platen_rate(0.0)
    world.set_valve_open(False)
    n_all = len(world.stations)
    n = n_all if args.stations is None else max(1, min(args.stations, n_all))
    print(f"photosoil demo: sheared to {world.platen_displacement_mm():.2f} mm at {rate} mm/min, "
          f"cell {world.pressure_kPa('cell'):.0f} kPa; rendering {n} photos at scale {args.scale}")
    t0 = time.perf_counter()

    def progress(i, total, seconds):
        print(f"  photo {i}/{total}  {seconds:.1f} s", flush=True)

    truth = render_photo_set(world, args.out, scale=args.scale, stations=range(n), jpeg=args.jpeg,
                             progress=progress)
    spec = world.specimen_geometry()
    print(f"photo set: {args.out.resolve()}  ({n} images, {time.perf_counter() - t0:.0f} s)")
    print(f"truth:     {truth.resolve()}")
    print(f"true soil volume: {spec.soil_volume():.1f} mm³  (soil model {world.soil.volume_mm3:.1f} mm³; "
          f"ΔV/V0 = {100 * world.soil.volumetric_strain:+.3f} %; water into the specimen "
          f"{world.soil.water_volume_change_mm3:+.1f} mm³)")
    return 0
