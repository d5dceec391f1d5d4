"""Reconstruction accuracy on the named scenarios of scenarios.py, judged against the issue's limits.

    .venv/bin/python tests/benchmarks/bench_scenarios.py [--scale S] [--only NAME[,NAME]] [--out DIR]
                                                          [--rerender | --stamp]
    .venv/bin/python tests/benchmarks/bench_scenarios.py --list

Scenarios: the paper's steel cylinder at 0/200/400/600 kPa with a ChArUco sheet and with ArUco
markers on the steel (``steel_<style>_<kPa>``), the sheared sand 4 mm off a tilted cell's axis
(``eccentric_<style>``), and two layouts the shipped configs do not know (``unseen_aruco4x4``,
``unseen_charuco6x6``). ``--list`` prints them.

Each is rendered once, into ``DIR/<name>_<scale>`` (default DIR: out/bench/scenarios; one set
after another, the renderer using its 2 workers) and stamped with a hash of what decides its
pixels (``scenario.json``, see scenario_sets.py). A set already there is not rendered again: it
is used only if its stamp is the scenario's as it is now, and otherwise reported STALE in the
table (``--rerender`` renders stale sets anew; ``--stamp`` stamps sets rendered before stamps
existed once truth.json and a re-rendered photo show they are the scenario's). Beside the photos
are the files the product reads: ``targets.toml`` (the layout), ``rig.geometry.toml`` (NOMINAL
cell and specimen sizes only: catalogue wall and indices, a rounded z-range) and ``camera.toml``
(the simulated camera's own model: calibration is benchmarked apart). The reconstruction is given
exactly these three files, read by the product's own readers, as by hand:

    photosoil reconstruct DIR/<set> --camera DIR/<set>/camera.toml \\
        --targets DIR/<set>/targets.toml --rig DIR/<set>/rig.geometry.toml --out /tmp/rec

``bench_recon.evaluate`` reconstructs it from those files and compares with the truth, and one
table is printed: images used, soil-volume error and reported σ (% of the true volume),
the part of that error the rig file's own errors explain (``rig %``: its wall and indices against
the world's, through the reconstruction's reported dV/dp; not judged), membrane-target 3D RMS error
and RMS(error/σ) per coordinate (``e/σ``: the error less its rig-file part, which is common to
every point and stated apart as ``sigma_rig``; ``raw`` with it), pedestal and cap marker-corner
RMS, the fitted cell's outer radius at the true cell's mid-height minus the true one (not judged),
and pass/fail against issue 3's limits (ChArUco membrane: RMS ≤ 10 µm and volume within 0.02 %;
ArUco: RMS ≤ 30 µm and 0.05 %; uncertainties consistent within 2×, i.e. membrane RMS(error/σ)
in [0.5, 2] and |volume error| ≤ 2 σ). Results are also kept in ``DIR/results.json``.

``--scale S`` renders and evaluates every chosen scenario at S × 4928 × 3264 (default: each
scenario's own, 0.5, or 0.25 for the two unseen layouts). ``--only`` takes comma-separated
names or prefixes (``--only steel_charuco`` = the four pressures).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

from photosoil_lab.cmd_calibrate import check_camera_size, read_camera_file  # noqa: E402
from tests.benchmarks.bench_recon import evaluate  # noqa: E402
from tests.benchmarks.scenario_sets import StaleSet, check_stamp, clear, render, stamp_checked  # noqa: E402
from tests.benchmarks.scenarios import SCENARIOS, Scenario  # noqa: E402

LIMITS = {"charuco": (0.010, 0.02), "aruco": (0.030, 0.05)}   # membrane RMS mm, |volume| %
SIGMA_FACTOR = 2.0


def choose(only: str | None) -> list[Scenario]:
    if not only:
        return list(SCENARIOS.values())
    out = []
    for tok in (t.strip() for t in only.split(",") if t.strip()):
        hits = [s for n, s in SCENARIOS.items() if n == tok] or \
               [s for n, s in SCENARIOS.items() if n.startswith(tok)]
        if not hits:
            raise SystemExit(f"--only {tok!r}: no such scenario (see --list): "
                             + ", ".join(SCENARIOS))
        out += [s for s in hits if s not in out]
    return out


def judge(r: dict) -> tuple[bool, list[str]]:
    """(pass, reasons it fails) against the issue's limits."""
    rms_lim, vol_lim = LIMITS[r["style"]]
    why = []
    if r["images_used"] < r["images"]:
        why.append(f"{r['images'] - r['images_used']} image(s) dropped")
    rms = r.get("membrane_rms_mm", float("nan"))
    if not rms <= rms_lim:
        why.append(f"membrane RMS {1000 * rms:.1f} > {1000 * rms_lim:.0f} µm")
    if not abs(r["volume_err_pct"]) <= vol_lim:
        why.append(f"|volume| {abs(r['volume_err_pct']):.4f} > {vol_lim} %")
    z = r.get("membrane_err_over_sigma", float("nan"))
    if not 1 / SIGMA_FACTOR <= z <= SIGMA_FACTOR:
        why.append(f"membrane RMS(err/σ) {z:.2f} outside [{1 / SIGMA_FACTOR:.1f}, {SIGMA_FACTOR:.0f}]")
    vs = r["volume_sigma_pct"]
    if not abs(r["volume_err_pct"]) <= SIGMA_FACTOR * vs:
        why.append(f"|volume err| = {abs(r['volume_err_pct']) / vs:.2f} σ" if vs > 0 else "volume σ not reported")
    return not why, why


def _um(r: dict, key: str) -> str:
    v = r.get(key)
    return f"{1000 * v:7.1f}" if v is not None else "      –"


def print_table(rows: list[tuple[Scenario, float, dict | None, str | None]]) -> None:
    head = (f"{'scenario':19} {'style':7} {'scale':>5} {'images':>6} {'vol err %':>9} {'σ %':>7} "
            f"{'err/σ':>6} {'rig %':>7} {'memb µm':>7} {'n':>4} {'e/σ':>5} {'raw':>5} {'ped µm':>7} "
            f"{'cap µm':>7} {'cell µm':>7}  result")
    print(head)
    print("-" * len(head))
    for sc, scale, r, err in rows:
        if r is None:
            print(f"{sc.name:19} {sc.style:7} {scale:5.2f} {'–':>6}  FAIL: {err}")
            continue
        ok, why = judge(r)
        vs = r["volume_sigma_pct"]
        zv = r["volume_err_pct"] / vs if vs > 0 else float("nan")
        print(f"{sc.name:19} {r['style']:7} {scale:5.2f} {r['images_used']:>3}/{r['images']:<2} "
              f"{r['volume_err_pct']:+9.4f} {vs:7.4f} {zv:+6.1f} "
              f"{r.get('volume_err_rig_part_pct', float('nan')):+7.4f} {_um(r, 'membrane_rms_mm')} "
              f"{r.get('membrane_n', 0):4d} {r.get('membrane_err_over_sigma', float('nan')):5.2f} "
              f"{r.get('membrane_err_over_sigma_raw', float('nan')):5.2f} "
              f"{_um(r, 'pedestal_rms_mm')} {_um(r, 'cap_rms_mm')} {_um(r, 'cell_radius_err_mm')}  "
              + ("pass" if ok else "FAIL: " + "; ".join(why)))
    done = [r for _, _, r, _ in rows if r is not None and r["volume_sigma_pct"] > 0]
    if len(done) > 1:
        import numpy as np
        z = np.array([r["volume_err_pct"] / r["volume_sigma_pct"] for r in done])
        print(f"volume error / reported σ over {len(done)} sets: RMS {np.sqrt(np.mean(z ** 2)):.2f} "
              f"(1 if σ is right), median |err|/σ {np.median(np.abs(z)):.2f}")


def stamp_sets(chosen: list[Scenario], args) -> int:
    """``--stamp``: check and stamp the chosen sets that have a truth.json but no stamp."""
    bad = 0
    for sc in chosen:
        scale = args.scale or sc.scale
        set_dir = args.out / f"{sc.name}_{scale:g}"
        if not (set_dir / "truth.json").exists():
            print(f"{sc.name}: no set at {set_dir}")
            continue
        t0 = time.perf_counter()
        try:
            path = stamp_checked(sc, scale, set_dir)
            print(f"{sc.name}: {json.loads(path.read_text())['stamped_by']} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        except StaleSet as exc:
            bad += 1
            print(f"{sc.name}: NOT stamped: {exc}", flush=True)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=None,
                    help="image scale for every chosen scenario (default: each one's own, 0.5 or 0.25)")
    ap.add_argument("--only", default=None, help="comma-separated scenario names or name prefixes")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "scenarios")
    ap.add_argument("--list", action="store_true", help="list the scenarios and exit")
    ap.add_argument("--render-only", action="store_true", help="render the sets, do not evaluate")
    ap.add_argument("--rerender", action="store_true",
                    help="render anew every chosen set whose stamp is not its scenario's (or is missing)")
    ap.add_argument("--stamp", action="store_true",
                    help="stamp chosen sets rendered before stamps existed, after checking truth.json "
                         "and one re-rendered photo against the scenario; then exit")
    ap.add_argument("--accept-world", default="",
                    help="comma-separated world keys (e.g. cell.wall_mm) in which a cached set may "
                         "differ from its scenario and still be judged, as a set of that other world "
                         "(its row says so); for sets rendered before a world change, when there is "
                         "no time to re-render")
    args = ap.parse_args()
    accept = tuple(k for k in args.accept_world.split(",") if k)
    if args.rerender and args.stamp:
        ap.error("--rerender and --stamp: choose one")
    chosen = choose(args.only)
    if args.list:
        for s in chosen:
            print(f"{s.name:19} {s.style:7} scale {s.scale:<4} {s.summary}")
        return 0
    if args.stamp:
        return stamp_sets(chosen, args)
    rows = []
    for sc in chosen:
        scale = args.scale or sc.scale
        set_dir = args.out / f"{sc.name}_{scale:g}"
        other: list[str] = []
        if args.rerender and (set_dir / "truth.json").exists():
            try:
                render(sc, scale, set_dir)
            except StaleSet as exc:
                print(f"{sc.name}: {exc.short.split(';')[0]}: rendering it anew", flush=True)
                clear(set_dir)
        if not (set_dir / "truth.json").exists():
            t0 = time.perf_counter()
            print(f"rendering {sc.name} at scale {scale:g} into {set_dir} ...", flush=True)
            render(sc, scale, set_dir, progress=lambda i, n, s: print(f"\r  {i}/{n}", end="", flush=True))
            print(f"\r  {sc.world.rig.stations * len(sc.world.rig.camera_heights_mm)} images in "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        else:
            try:
                other = check_stamp(sc, scale, set_dir, accept)
                if other:
                    print(f"{sc.name}: judged as a set of another world: {'; '.join(other)}", flush=True)
                render(sc, scale, set_dir, accept_world=accept)   # cached: refreshes the product's files
            except StaleSet as exc:
                print(f"{sc.name}: STALE: {exc}", flush=True)
                rows.append((sc, scale, None, f"STALE: {exc.short}"))
                continue
        if args.render_only:
            continue
        try:
            camera, _ = read_camera_file(set_dir / "camera.toml")      # as `photosoil reconstruct`
            first = cv2.imread(str(min(set_dir.glob("img_*.png"))), cv2.IMREAD_UNCHANGED)
            check_camera_size(camera, first.shape[1], first.shape[0], str(set_dir / "camera.toml"))
            r = evaluate(set_dir, layout=set_dir / "targets.toml", rig=set_dir / "rig.geometry.toml",
                         camera=camera)
            if other:
                r["other_world"] = other
            rows.append((sc, scale, r, None))
            print(f"{sc.name}: volume {r['volume_err_pct']:+.4f} %, membrane RMS "
                  f"{1000 * r.get('membrane_rms_mm', float('nan')):.1f} µm "
                  f"({r['t_detect_s']:.0f} s detection, {r['t_after_s']:.1f} s after)", flush=True)
        except Exception as exc:          # a failed reconstruction is a result, not a crash
            traceback.print_exc()
            rows.append((sc, scale, None, f"{type(exc).__name__}: {exc}"))
    if args.render_only:
        return 0
    print()
    print("scenario benchmark (issue 3 limits: ChArUco membrane RMS ≤ 10 µm and volume ≤ 0.02 %; "
          "ArUco RMS ≤ 30 µm and volume ≤ 0.05 %; σ consistent within 2×)")
    print_table(rows)
    for sc, _, r, _ in rows:
        if r is not None and r.get("other_world"):
            print(f"  {sc.name}: a set of another world than the scenario's now: {'; '.join(r['other_world'])}")
    notes = [(sc.name, r) for sc, _, r, _ in rows if r is not None and (r["warnings"] or r["dropped"])]
    for name, r in notes:
        for i, why in sorted(r["dropped"].items()):
            print(f"  {name}: image {i} dropped: {why}")
        for w in r["warnings"]:
            print(f"  {name}: warning: {w}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.json"
    saved = json.loads(path.read_text()) if path.exists() else {}
    saved.update({f"{sc.name}_{scale:g}": (r if r is not None else {"error": err})
                  for sc, scale, r, err in rows})
    path.write_text(json.dumps(saved, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
