"""``photosoil demo``: the main job on the embedded defaults, against the simulated rig.

1. calibrates the camera from ChArUco board photos (rendered in air by the simulated camera);
2. shears the simulated specimen to a displacement at 1 mm/min, stops and shuts drainage;
3. photographs it from every station of the rotary stage;
4. reconstructs the photo set and prints the photo volume next to the water-volume reading and
   the simulation's true volume (the truth is printed for the demo only: the reconstruction
   never reads it).
The acquisition service (procedures, storage, dashboard) will grow this into a whole test.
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
    p.add_argument("--stations", type=int, default=None, help="photograph only the first N stations")
    p.add_argument("--displacement-mm", type=float, default=6.0,
                   help="axial displacement applied before the photo set (default 6 mm)")
    p.add_argument("--world", type=Path, default=None, help="world TOML (default: embedded)")
    p.add_argument("--targets", type=Path, default=None, help="target-layout TOML (default: embedded)")
    p.add_argument("--jpeg", action="store_true", help="write JPEG instead of PNG")
    p.add_argument("--render-only", action="store_true", help="stop after the photo set")
    p.set_defaults(func=run)


def _calibrate(world, out: Path, scale: float) -> Path:
    from photosoil_lab.cmd_calibrate import write_camera_file
    from photosoil_lab.config import load_config
    from recon.calibration import CalibrationBoard, calibrate_charuco, detect_board
    from recon.io import list_images, read_gray
    from tests.fakes.calibration import render_calibration_set

    board = load_config(Path(__file__).resolve().parents[1] / "config" / "calibration-board.toml",
                        CalibrationBoard)
    render_calibration_set(world, out, n=14, scale=scale, board=board)
    images = [read_gray(p) for p in list_images(out)]
    h, w = images[0].shape
    result = calibrate_charuco([detect_board(img, board) for img in images], board, (w, h))
    path = out / "camera.toml"
    write_camera_file(path, result.camera, {"method": "charuco", "rms_px": result.rms_px,
                                            "n_images": result.n_images_used})
    print(f"camera calibrated from {result.n_images_used} board photos: RMS {result.rms_px:.3f} px, "
          f"fx {result.camera.fx:.1f} px → {path}")
    return path


def run(args) -> int:
    from photosoil_lab.sim import simulated_world
    from tests.fakes.clock import SimClock
    from tests.fakes.render import render_photo_set

    if not 0 < args.scale <= 1:
        print(f"photosoil demo: --scale {args.scale}: expected 0 < scale ≤ 1", file=sys.stderr)
        return 2
    clock = SimClock(speed=None)
    world = simulated_world(args.world, args.targets, clock=clock)
    t0 = time.perf_counter()
    camera_file = None if args.render_only else _calibrate(world, args.out / "calibration", args.scale)

    world.set_pressure_target("cell", 100.0)
    clock.advance(60.0)
    burette0 = world.controller_volume_mm3("back")
    rate = 1.0  # mm/min, as in the paper's drained test
    world.set_platen_rate(rate)
    clock.advance(args.displacement_mm / rate * 60.0)
    world.set_platen_rate(0.0)
    world.set_valve_open(False)
    n_all = len(world.stations)
    n = n_all if args.stations is None else max(1, min(args.stations, n_all))
    print(f"sheared to {world.platen_displacement_mm():.2f} mm at {rate} mm/min, cell "
          f"{world.pressure_kPa('cell'):.0f} kPa, drainage shut; photographing {n} stations "
          f"at scale {args.scale}")

    def progress(i, total, seconds):
        print(f"  photo {i}/{total}  {seconds:.1f} s", flush=True)

    set_dir = args.out / "photos"
    truth = render_photo_set(world, set_dir, scale=args.scale, stations=range(n), jpeg=args.jpeg,
                             progress=progress)
    v_true = world.specimen_geometry().soil_volume()
    water_in = burette0 - world.controller_volume_mm3("back")
    print(f"photo set: {set_dir.resolve()}  ({n} images; truth beside them: {truth.name})")
    if args.render_only:
        print(f"true soil volume: {v_true:.1f} mm³")
        return 0

    from photosoil_lab.cmd_reconstruct import run as reconstruct
    ns = argparse.Namespace(set_dir=set_dir, camera=camera_file, targets=args.targets or _default_targets(world),
                            rig=None, out=args.out / "reconstruction", workers=2, no_refine=False)
    rc = reconstruct(ns)
    if rc != 0:
        return rc
    import json
    result = json.loads((args.out / "reconstruction" / "result.json").read_text())
    v = result["volume"]["soil_mm3"]
    s = result["volume"]["sigma_mm3"]
    v0 = world.soil.volume0_mm3
    print()
    print(f"{'':24}{'volume mm³':>14}{'ΔV/V0':>10}")
    print(f"{'photogrammetry':24}{v:14.1f}{100 * (v / v0 - 1):+9.3f}%   (± {s:.1f} mm³)")
    print(f"{'water volume (burette)':24}{v0 + water_in:14.1f}{100 * water_in / v0:+9.3f}%")
    print(f"{'simulation truth':24}{v_true:14.1f}{100 * (v_true / v0 - 1):+9.3f}%")
    print(f"photo volume − truth: {100 * (v / v_true - 1):+.4f} %   ({time.perf_counter() - t0:.0f} s in all)")
    return 0


def _default_targets(world) -> Path:
    """The embedded layout as a file, so the reconstruction reads it like a lab's config."""
    style = world.layout.membrane_style
    return Path(__file__).resolve().parents[1] / "config" / f"targets.{style}.toml"
