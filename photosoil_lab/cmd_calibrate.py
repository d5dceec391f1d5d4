"""``photosoil calibrate``: make a camera file from ChArUco board photos, or from PhotoModeler.

    photosoil calibrate IMAGES... --board config/calibration-board.toml --out camera.toml
    photosoil calibrate --from-photomodeler params.toml --out camera.toml

IMAGES are image files or directories of them (.png, .jpg, .jpeg, .tif, .tiff), all at the size
the rig will photograph at. Photograph the whole board 15–25 times, tilted 20–40° in varied
directions, near the rig's working distance, covering the frame's corners too.

A PhotoModeler parameter file holds the values of its camera dialog (the paper's Table 2)::

    f_mm = 53.3864          # focal length
    format_w_mm = 23.9982   # format size
    format_h_mm = 15.8961
    width_px = 4928         # image size
    height_px = 3264
    px_mm = 12.0865         # principal point, from the upper-left corner of the format
    py_mm = 8.1022
    K1 = 5.443e-5           # radial, mm⁻²
    K2 = -2.266e-9          # radial, mm⁻⁴
    P1 = -3.094e-6          # decentring, mm⁻¹
    P2 = 2.023e-6
    y_up = true             # Eq. 29 applied with y up (photogrammetric convention); see
                            # recon.calibration.PhotoModelerCamera

The camera file (TOML) has a ``[camera]`` table (width, height, fx, fy, cx, cy, k1, k2, p1, p2,
k3: OpenCV's model, pixel (0, 0) the centre of the top-left pixel) and a ``[calibration]``
table recording how it was made. Exit status 2 with a message for anything unusable.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import sys
import tomllib
from dataclasses import asdict, fields
from pathlib import Path

from photosoil_lab.config import ConfigError, config_from_dict, load_config, toml_value
from recon.calibration import (CalibrationBoard, CalibrationError, PhotoModelerCamera,
                               calibrate_charuco, detect_board)
from recon.camera import CameraModel

CAMERA_FORMAT = "photosoil-camera/1"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")

__all__ = ["CameraFileError", "write_camera_file", "read_camera_file", "check_camera_size",
           "add_parser", "run"]


class CameraFileError(ConfigError):
    """A camera file that cannot be used (or a camera that does not fit the images)."""


# ----------------------------------------------------------------------------------------------
# The camera file
# ----------------------------------------------------------------------------------------------
def write_camera_file(path: str | Path, camera: CameraModel, calibration: dict) -> Path:
    """Write ``camera`` and a ``[calibration]`` record (flat values, lists, small tables)."""
    path = Path(path)
    lines = ["# PhotoSoil Lab camera file: OpenCV pinhole + Brown distortion at one image size.",
             "# Pixels: (0, 0) is the centre of the top-left pixel, x right, y down.",
             f"format = {toml_value(CAMERA_FORMAT)}", "", "[camera]"]
    lines += [f"{k} = {toml_value(getattr(camera, k))}" for k in _CAMERA_KEYS]
    lines += ["", "[calibration]"]
    tables = {k: v for k, v in calibration.items() if isinstance(v, dict)}
    for k, v in calibration.items():
        if k not in tables:
            lines.append(f"{k} = {toml_value(v)}")
    for k, v in tables.items():
        lines += ["", f"[calibration.{k}]"] + [f"{kk} = {toml_value(vv)}" for kk, vv in v.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def read_camera_file(path: str | Path) -> tuple[CameraModel, dict]:
    """The camera and its ``[calibration]`` record from a camera file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CameraFileError(f"{path}: cannot read the camera file ({exc.strerror or exc})") \
            from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CameraFileError(f"{path}: not a camera file (not valid TOML: {exc})") from exc
    cam = data.get("camera")
    if not isinstance(cam, dict) or not {"width", "height", "fx", "fy"} <= set(cam):
        raise CameraFileError(
            f"{path}: not a camera file (expected a [camera] table with width, height, fx, fy, "
            "cx, cy, k1, k2, p1, p2, k3; make one with `photosoil calibrate`)")
    fmt = data.get("format", CAMERA_FORMAT)
    if fmt != CAMERA_FORMAT:
        raise CameraFileError(f"{path}: format = {fmt!r}: expected {CAMERA_FORMAT!r}")
    try:
        camera = config_from_dict(cam, CameraModel, source=f"{path}: [camera]")
    except ConfigError as exc:
        raise CameraFileError(str(exc)) from exc
    return camera, dict(data.get("calibration", {}))


def check_camera_size(camera: CameraModel, width: int, height: int, source: str = "camera") -> None:
    """Raise if the camera was calibrated at another image size than the images'."""
    if (camera.width, camera.height) != (int(width), int(height)):
        hint = ""
        s = width / camera.width
        if abs(height / camera.height - s) < 1e-3:
            hint = (f" (the images are the camera's size × {s:g}: photograph at the calibrated "
                    "size, or calibrate at this one)")
        raise CameraFileError(f"{source}: camera file is for {camera.width}×{camera.height} px but "
                              f"the images are {int(width)}×{int(height)} px{hint}")


# ----------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------
def add_parser(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="make a camera file from ChArUco board photos",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="*", help="board photos, or directories of them")
    p.add_argument("--board", help="board file (see config/calibration-board.toml)")
    p.add_argument("--from-photomodeler", metavar="PARAMS",
                   help="convert a PhotoModeler calibration instead of calibrating")
    p.add_argument("--out", required=True, help="camera file to write")
    p.add_argument("--force", action="store_true", help="replace an existing camera file")
    p.add_argument("--refine", choices=("edges", "subpix"), default="edges",
                   help="corner refinement: edge crossings (default, unbiased) or cornerSubPix")
    p.add_argument("--free-k3", action="store_true", help="also fit k3 (wide-angle lenses)")
    p.add_argument("--max-rms-px", type=float, default=1.0,
                   help="refuse a calibration whose RMS error exceeds this (default 1 px)")
    p.set_defaults(func=run)


def _fail(message: str) -> int:
    print(f"photosoil calibrate: {message}", file=sys.stderr)
    return 2


def run(args) -> int:
    out = Path(args.out)
    if out.exists() and not args.force:
        return _fail(f"{out} exists; pass --force to replace it")
    try:
        if args.from_photomodeler:
            if args.images or args.board:
                return _fail("--from-photomodeler takes no images or --board")
            return _run_photomodeler(Path(args.from_photomodeler), out)
        if not args.board:
            return _fail("--board is required to calibrate from images "
                         "(see config/calibration-board.toml)")
        if not args.images:
            return _fail("no images given")
        return _run_board(args, out)
    except CalibrationError as exc:
        return _fail(str(exc))
    except ConfigError as exc:
        return _fail(str(exc))


def _run_photomodeler(params: Path, out: Path) -> int:
    pm = load_config(params, PhotoModelerCamera)
    camera, miss_px = pm.to_opencv()
    write_camera_file(out, camera, {
        "method": "photomodeler", "date": _now(), "source": str(params),
        "fit_max_residual_px": miss_px, "photomodeler": asdict(pm)})
    print(f"photosoil calibrate: {params} → {out}")
    print(f"  {camera.width}×{camera.height} px  fx {camera.fx:.2f}  fy {camera.fy:.2f}  "
          f"cx {camera.cx:.2f}  cy {camera.cy:.2f}  k1 {camera.k1:.5f}  k2 {camera.k2:.5f}  "
          f"p1 {camera.p1:.2e}  p2 {camera.p2:.2e}  k3 {camera.k3:.4f}")
    print(f"  OpenCV model reproduces the PhotoModeler correction within {miss_px:.4f} px")
    return 0


def collect_images(items: list[str]) -> list[Path]:
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise CalibrationError(f"{p}: no images ({', '.join(IMAGE_SUFFIXES)}) in the "
                                       "directory")
            paths += found
        elif p.exists():
            paths.append(p)
        else:
            raise CalibrationError(f"{p}: no such file or directory")
    return paths


def _run_board(args, out: Path) -> int:
    import cv2

    board = load_config(args.board, CalibrationBoard)
    paths = collect_images(args.images)
    print(f"photosoil calibrate: {len(paths)} images, board {board.describe()}")
    detections, size = [], None
    for k, path in enumerate(paths):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{path}: cannot read the image (not an image file, or a "
                                   "format OpenCV cannot decode)")
        h, w = img.shape
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise CalibrationError(f"{path}: {w}×{h} px, but {paths[0].name} is "
                                   f"{size[0]}×{size[1]} px: calibrate one image size at a time")
        det = detect_board(img, board, refine=args.refine)
        detections.append(det)
        note = f", {det.n_edge_fallback} at cornerSubPix" if det.n_edge_fallback else ""
        print(f"  [{k + 1:>{len(str(len(paths)))}}/{len(paths)}] {path.name}: "
              f"{det.n_corners} corners, {det.n_board_markers} markers{note}", flush=True)
    _check_board_seen(detections, board, args.board)
    cornerless = [p.name for p, d in zip(paths, detections) if d.n_board_markers >= 4
                  and d.n_corners == 0]
    if cornerless:
        print(f"  note: {len(cornerless)} images show the board's markers but no corners "
              f"({', '.join(cornerless[:4])}{' …' if len(cornerless) > 4 else ''}): if the "
              f"board is fully in view, check squares_x, squares_y and legacy_pattern")
    res = calibrate_charuco(detections, board, size, fix_k3=not args.free_k3)
    for o in res.outliers:
        print(f"  left out {paths[o.index].name}: {o.reason}")
    if res.rms_px > args.max_rms_px:
        raise CalibrationError(
            f"RMS reprojection error {res.rms_px:.2f} px exceeds {args.max_rms_px:g} px: the "
            f"board file {args.board} (squares_x, squares_y, legacy_pattern) probably does not "
            "match the printed board, or the images are blurred")
    c = res.camera
    write_camera_file(out, c, {
        "method": "charuco", "date": _now(), "rms_px": res.rms_px,
        "n_images": res.n_images_used, "n_corners": res.n_corners,
        "refine": args.refine, "fix_k3": not args.free_k3,
        "images": [p.name for p in paths],
        "per_image_rms_px": list(res.per_image_rms_px),
        "outliers": [{"image": paths[o.index].name, "reason": o.reason} for o in res.outliers],
        "board": {f.name: getattr(board, f.name) for f in fields(board)},
        "std": {k: v for k, v in res.intrinsics_std.items() if v > 0},
    })
    sd = res.intrinsics_std
    print(f"camera {c.width}×{c.height} px: fx {c.fx:.2f} ± {sd.get('fx', 0):.2f}  "
          f"fy {c.fy:.2f} ± {sd.get('fy', 0):.2f}  cx {c.cx:.2f} ± {sd.get('cx', 0):.2f}  "
          f"cy {c.cy:.2f} ± {sd.get('cy', 0):.2f}")
    print(f"  k1 {c.k1:.5f}  k2 {c.k2:.5f}  p1 {c.p1:.2e}  p2 {c.p2:.2e}  k3 {c.k3:.4f}")
    print(f"  RMS {res.rms_px:.3f} px over {res.n_corners} corners in {res.n_images_used} of "
          f"{len(paths)} images → {out}")
    return 0


def _check_board_seen(detections, board: CalibrationBoard, board_file: str) -> None:
    """A clear message when no image shows the described board."""
    if any(d.n_corners for d in detections):
        return
    foreign = sorted({i for d in detections for i in d.foreign_marker_ids})
    if any(d.n_board_markers for d in detections):
        raise CalibrationError(
            f"markers of the board were found but no chessboard corners: squares_x/squares_y "
            f"or legacy_pattern in {board_file} do not match the printed board "
            f"({board.describe()})")
    if foreign:
        shown = ", ".join(map(str, foreign[:8])) + (" …" if len(foreign) > 8 else "")
        raise CalibrationError(
            f"no marker of the board ({board.describe()}) in any image, but {board.dictionary} "
            f"markers {shown} were found: dictionary, first_id or the board size in {board_file} "
            "is wrong")
    raise CalibrationError(
        f"no {board.dictionary} markers in any image: check dictionary in {board_file}, and "
        "that the photos show the board sharply")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")
