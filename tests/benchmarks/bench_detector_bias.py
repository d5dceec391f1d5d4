"""The detector's bias shared by every target of a kind, measured on rendered sets.

    .venv/bin/python tests/benchmarks/bench_detector_bias.py SET_DIR [SET_DIR ...] [--every 4]
                                                             [--cache DIR]

For every sighting of a water target (ChArUco X-corner; ArUco marker corner on the membrane,
pedestal or cap), the detected pixel minus tests/fermat.py's projection of the true point (a
projector that shares nothing with recon/) is taken along the image direction in which the
point would move if it moved radially outward from the specimen's axis (1 µm, projected the same
way). Per set and kind: the least-squares radial shift that explains those residuals (µm) and
the same bias in pixels (its size × the RMS image motion per µm). A random error averages out
over the sightings; what is left is a bias common to the kind — the figure
``recon.uncertainty.DETECTION_BIAS_PX`` takes its standard uncertainty from (their RMS over sets
and kinds is printed last). Sets are any rendered photo set with a truth.json (bench_recon's,
bench_scenarios'); detections are made with the set's targets.toml if it has one, else the
shipped layout of its style, and kept in ``--cache`` (default out/bench/detector_bias).
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def detections(set_dir: Path, cache: Path):
    from photosoil_lab.config import load_config
    from recon.io import detect_photo_set, list_images
    from recon.targets import TargetLayout
    path = cache / f"{set_dir.name}.det.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    truth = json.loads((set_dir / "truth.json").read_text())
    style = truth["layout"]["membrane_style"]
    layout_file = set_dir / "targets.toml"
    if not layout_file.exists():
        layout_file = ROOT / "config" / f"targets.{style}.toml"
    layout = load_config(layout_file, TargetLayout)
    print(f"detecting {set_dir} ...", flush=True)
    dets = [r.detections for r in detect_photo_set(list_images(set_dir), layout, workers=2)]
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(dets))
    return dets


def radial_bias(set_dir: Path, dets, every: int) -> dict[str, tuple[float, float, int]]:
    """kind → (radial shift µm, bias px, sightings)."""
    from tests import fermat as F
    truth = json.loads((set_dir / "truth.json").read_text())
    cell = F.Cell.from_truth(truth["cell"])
    images = {im["file"]: im for im in truth["images"]}
    files = sorted(images)
    ped = [t["centre"] for t in truth["targets"].values() if t["group"] == "pedestal"]
    axis_xy = np.mean(ped, 0)[:2]
    acc: dict[str, list[float]] = {}

    def add(kind, residual, X, cam):
        X = np.asarray(X, float)
        out = np.r_[X[:2] - axis_xy, 0.0]
        out /= np.linalg.norm(out)
        q0 = F.project(X, "water", cam, cell)
        q1 = F.project(X + 0.001 * out, "water", cam, cell)
        if not (np.isfinite(q0).all() and np.isfinite(q1).all()):
            return
        d = q1 - q0
        a = acc.setdefault(kind, [0.0, 0.0, 0])
        a[0] += float(residual @ d)
        a[1] += float(d @ d)
        a[2] += 1

    for i in range(0, len(files), every):
        cam = F.Camera.from_truth(truth["camera"], images[files[i]])
        det = dets[i]
        for cid, p in zip(det.corner_ids, det.corner_points):
            t = truth["targets"][f"corner:{cid}"]
            q = F.project(t["point"], "water", cam, cell)
            if np.isfinite(q).all():
                add("X-corner", p - q, t["point"], cam)
        for mid, quad in zip(det.marker_ids, det.marker_corners):
            t = truth["targets"].get(f"marker:{mid}")
            if t is None or t["medium"] != "water":
                continue
            for k in range(4):
                q = F.project(t["corners"][k], "water", cam, cell)
                if np.isfinite(q).all():
                    add(f"{t['group']} marker corner", quad[k] - q, t["corners"][k], cam)
    return {k: (a / b, a / b * np.sqrt(b / n), n) for k, (a, b, n) in acc.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="+", type=Path)
    ap.add_argument("--every", type=int, default=4, help="use every N-th image (default 4)")
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench" / "detector_bias")
    args = ap.parse_args()
    rows = []
    print(f"{'set':24} {'kind':24} {'sightings':>9} {'radial µm':>10} {'bias px':>9}")
    for s in args.sets:
        for kind, (um, px, n) in sorted(radial_bias(s, detections(s, args.cache), args.every).items()):
            rows.append((kind, px))
            print(f"{s.name:24} {kind:24} {n:9d} {um:+10.3f} {px:+9.4f}", flush=True)
    for label, pick in (("marker corners", lambda k: "marker" in k), ("X-corners", lambda k: k == "X-corner")):
        v = np.array([px for k, px in rows if pick(k)])
        if len(v):
            print(f"{label}: bias RMS {np.sqrt(np.mean(v ** 2)):.4f} px over {len(v)} groups "
                  f"(range {v.min():+.4f} … {v.max():+.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
