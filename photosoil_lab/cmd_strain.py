"""``photosoil strain REF_RESULT CUR_RESULT``: local strains between two reconstructed photo sets.

Reads the 3D membrane targets of two ``result.json`` files (``photosoil reconstruct``), computes
the vertical, circumferential and shear strain fields on the unrolled membrane and writes
``strain.json`` and PNG maps (plus a 3D shape view coloured by vertical strain) into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def add_parser(sub) -> None:
    p = sub.add_parser("strain", help="local strain maps between two reconstructed photo sets",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reference", type=Path, help="result.json of the reference photo set")
    p.add_argument("current", type=Path, help="result.json of the deformed photo set")
    p.add_argument("--targets", type=Path, required=True, help="target-layout TOML")
    p.add_argument("--out", type=Path, default=Path("."), help="output folder")
    p.set_defaults(func=run)


def _points(path: Path) -> dict[str, np.ndarray]:
    """The result's membrane points, with the board corners inside a shear band (left out of the
    volume, good enough to map the strains across the band)."""
    try:
        data = json.loads(path.read_text())
        pts = {k: np.array(v["xyz"], float) for k, v in data["points"].items()}
        pts.update({k: np.array(v["xyz"], float)
                    for k, v in data.get("points_in_shear_band", {}).items()})
        return pts
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a reconstruction result ({exc})") from exc


def run(args) -> int:
    import cv2

    from photosoil_lab.config import load_config
    from recon.io import write_json
    from recon.strain import local_strains
    from recon.strain_maps import shape_image, strain_map_image
    from recon.targets import TargetLayout

    layout = load_config(args.targets, TargetLayout)
    try:
        ref, cur = _points(args.reference), _points(args.current)
        field = local_strains(ref, cur, layout)
    except ValueError as exc:
        print(f"photosoil strain: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for which in ("vertical", "circumferential", "shear"):
        cv2.imwrite(str(args.out / f"strain_{which}.png"), strain_map_image(field, which))
    values = {k: v[0] for k, v in field.at_targets.items()}
    cv2.imwrite(str(args.out / "shape.png"), shape_image(cur, values))
    write_json(args.out / "strain.json", {
        "format": "photosoil-strain/1", "measure": field.measure,
        "theta_deg": field.theta_deg, "z_mm": field.z_mm,
        "vertical": np.where(np.isfinite(field.vertical), field.vertical, None).tolist(),
        "circumferential": np.where(np.isfinite(field.circumferential), field.circumferential, None).tolist(),
        "shear": np.where(np.isfinite(field.shear), field.shear, None).tolist(),
        "at_targets": {k: list(v) for k, v in field.at_targets.items()}})
    v = np.nanmean(field.vertical)
    print(f"mean vertical strain {v:+.4f}, circumferential {np.nanmean(field.circumferential):+.4f} "
          f"({field.measure}); maps in {args.out}")
    return 0
