"""A scenario's rendered photo set on disk, and the check that its photos are the scenario's.

``render(scenario, scale, dir)`` renders a set once and stamps it: ``scenario.json`` beside
``truth.json`` holds the SHA-256 of everything that decides the pixels — the world's config
(specimen, cell, camera, stations, render settings), the target layout, the procedure run
before the photographs and the image scale — and that configuration itself. On a set that is
already there it renders nothing, and writes the product's files (``targets.toml``,
``rig.geometry.toml``, ``camera.toml``) only if the stamp matches the scenario as it is now;
otherwise it raises ``StaleSet`` naming what changed and how to re-render. The nominal rig
file is not in the stamp: it is what the lab types, not what the camera saw.

The stamp covers configuration, not code: a change in tests/fakes that moves pixels under the
same configuration needs a re-render by hand (``bench_scenarios.py --rerender``).

A set rendered before stamps existed is refused too, until ``stamp_checked`` has checked it by
other means and stamped it: its truth.json must equal (to 1e-9) the truth the current scenario
gives — every image's pose, the cell, every target's 3D point and corners, the soil volume,
the camera — and its first photo must come out pixel for pixel the same when rendered again
(the render settings and the renderer's code are not in truth.json).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

STAMP = "scenario.json"
STAMP_FORMAT = "photosoil-scenario-stamp/1"
RENDERED_FILES = ("truth.json", STAMP, "targets.toml", "rig.geometry.toml", "camera.toml")


class StaleSet(RuntimeError):
    """A cached set whose photos were not (or not provably) rendered from the scenario;
    ``short``: the reason in a few words (for a table row)."""

    def __init__(self, message: str, short: str = "") -> None:
        super().__init__(message)
        self.short = short or message


def pixel_config(scenario, scale: float) -> dict:
    """Everything that decides a scenario set's pixels, as plain JSON values."""
    return {"world": dataclasses.asdict(scenario.world), "layout": dataclasses.asdict(scenario.layout),
            "procedure": dataclasses.asdict(scenario.procedure), "scale": float(scale)}


def pixel_hash(config: dict) -> str:
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _rerender_hint(scenario, scale: float, set_dir: Path) -> str:
    return (f"re-render it: tests/benchmarks/bench_scenarios.py --only {scenario.name} --scale {scale:g} "
            f"--rerender (deletes its photos and truth and renders anew, several minutes), or delete {set_dir}")


def _differences(old, new, path: str = "", out: list | None = None) -> list[str]:
    out = [] if out is None else out
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            _differences(old.get(k), new.get(k), f"{path}.{k}" if path else str(k), out)
    elif old != new:
        out.append(f"{path}: {old!r} → {new!r}")
    return out


def check_stamp(scenario, scale: float, set_dir: Path, accept_world: tuple[str, ...] = ()) -> list[str]:
    """Raise ``StaleSet`` unless ``set_dir``'s stamp says its photos are the scenario's now.

    ``accept_world``: world keys (e.g. ``cell.wall_mm``) in which the set may differ from the
    scenario: such a set is a true photo set of a slightly other world (its truth.json is its
    own) and the product's files (layout, nominal rig) do not depend on those keys, so it is
    still judged; returns the differences so the caller can say so. Anything else that differs
    (layout, procedure, scale, other world keys) still raises."""
    set_dir = Path(set_dir)
    path = set_dir / STAMP
    if not path.exists():
        raise StaleSet(
            f"{set_dir}: no {STAMP} (rendered before sets were stamped), so nothing says its photos "
            f"are scenario {scenario.name} as it is now. Check and stamp it: "
            f"tests/benchmarks/bench_scenarios.py --only {scenario.name} --scale {scale:g} --stamp "
            f"(compares truth.json with the scenario and re-renders one photo); or "
            + _rerender_hint(scenario, scale, set_dir), "not stamped (--stamp or --rerender)")
    stamp = json.loads(path.read_text())
    now = pixel_config(scenario, scale)
    if stamp.get("sha256") != pixel_hash(now):
        diff = _differences(stamp.get("config", {}), json.loads(json.dumps(now)))
        allowed = tuple(f"world.{k}:" for k in accept_world)
        if diff and allowed and all(d.startswith(allowed) for d in diff):
            return diff
        shown = "; ".join(diff[:6]) + (f"; … ({len(diff)} in all)" if len(diff) > 6 else "")
        raise StaleSet(f"{set_dir}: its photos were rendered from another configuration of scenario "
                       f"{scenario.name} ({shown or 'hash differs'}); " + _rerender_hint(scenario, scale, set_dir),
                       f"rendered from another config ({diff[0] if diff else 'hash differs'}"
                       f"{f', +{len(diff) - 1}' if len(diff) > 1 else ''}; --rerender)")
    return []


def write_stamp(scenario, scale: float, set_dir: Path, how: str) -> Path:
    config = pixel_config(scenario, scale)
    path = Path(set_dir) / STAMP
    path.write_text(json.dumps({"format": STAMP_FORMAT, "scenario": scenario.name, "scale": float(scale),
                                "sha256": pixel_hash(config), "stamped_by": how, "config": config},
                               indent=1, allow_nan=False), encoding="utf-8")
    return path


def render(scenario, scale: float, out_dir: Path, progress=None, accept_world: tuple[str, ...] = ()) -> Path:
    """Run the scenario's procedure in a fresh world and photograph it from every station into
    ``out_dir``, then stamp it; a set already there (``truth.json``) is checked, not rendered
    (``StaleSet`` if its stamp is not the scenario's). Writes the product's files either way."""
    from tests.benchmarks.scenarios import world_of, write_product_files
    from tests.fakes.render import render_photo_set
    out_dir = Path(out_dir)
    if (out_dir / "truth.json").exists():
        check_stamp(scenario, scale, out_dir, accept_world)
        world = world_of(scenario)
    else:
        world = world_of(scenario)
        render_photo_set(world, out_dir, scale=scale, progress=progress)
        write_stamp(scenario, scale, out_dir, "render")
    write_product_files(scenario, out_dir, world.camera_model().scaled(scale))
    return out_dir


def clear(set_dir: Path) -> None:
    """Delete a rendered set's photos and the files ``render`` wrote (nothing else)."""
    set_dir = Path(set_dir)
    for p in list(set_dir.glob("img_*.png")) + list(set_dir.glob("img_*.jpg")):
        p.unlink()
    for name in RENDERED_FILES:
        (set_dir / name).unlink(missing_ok=True)


def _truth_mismatches(old, new, path: str = "", out: list | None = None, tol: float = 1e-9) -> list[str]:
    out = [] if out is None else out
    if isinstance(old, dict) and isinstance(new, dict):
        if set(old) != set(new):
            out.append(f"{path}: keys differ ({len(set(old) ^ set(new))})")
        for k in sorted(set(old) & set(new)):
            _truth_mismatches(old[k], new[k], f"{path}.{k}" if path else k, out, tol)
    elif isinstance(old, list) and isinstance(new, list) and len(old) == len(new) and \
            not all(isinstance(x, (int, float)) for x in old + new):
        for i, (a, b) in enumerate(zip(old, new)):
            _truth_mismatches(a, b, f"{path}[{i}]", out, tol)
    elif isinstance(old, (int, float, list)) and isinstance(new, (int, float, list)) and \
            not isinstance(old, bool):
        a, b = np.asarray(old, float), np.asarray(new, float)
        if a.shape != b.shape or not np.allclose(a, b, rtol=tol, atol=tol):
            out.append(f"{path}: {old if a.size < 4 else a.shape} vs {new if b.size < 4 else b.shape}")
    elif old != new:
        out.append(f"{path}: {old!r} vs {new!r}")
    return out


def stamp_checked(scenario, scale: float, set_dir: Path) -> Path:
    """Stamp an unstamped set after checking its photos are the scenario's by other means (see
    the module's docstring); raises ``StaleSet`` with what differs otherwise."""
    import cv2

    from tests.benchmarks.scenarios import world_of
    from tests.fakes.render import image_seed, render_view
    from tests.fakes.truth import photo_set_truth
    set_dir = Path(set_dir)
    if (set_dir / STAMP).exists():
        check_stamp(scenario, scale, set_dir)
        return set_dir / STAMP
    old = json.loads((set_dir / "truth.json").read_text())
    world = world_of(scenario)
    images = []
    for st in world.stations:
        pose = world.camera_pose(st.camera, st.azimuth_deg)
        images.append({"file": f"img_{st.index:03d}.png", "station": st.index, "camera": st.camera,
                       "azimuth_deg": st.azimuth_deg, "R": pose.R.tolist(), "t": pose.t.tolist()})
    new = json.loads(json.dumps(photo_set_truth(world, images, scale)))
    bad = _truth_mismatches(old, new)
    photos = sorted(p.name for p in set_dir.glob("img_*.png"))
    if photos != [im["file"] for im in images]:
        bad.append(f"photos: {len(photos)} files, the scenario has {len(images)} stations")
    if not bad:
        st = world.stations[0]
        again = render_view(world, world.camera_pose(st.camera, st.azimuth_deg), scale,
                            seed=image_seed(world, st.index))
        have = cv2.imread(str(set_dir / images[0]["file"]), cv2.IMREAD_UNCHANGED)
        if have is None or have.shape != again.shape or not np.array_equal(have, again):
            n = "unreadable" if have is None or have.shape != again.shape else \
                f"{int(np.count_nonzero(have != again))} pixels differ"
            bad.append(f"{images[0]['file']} rendered again: {n}")
    if bad:
        raise StaleSet(f"{set_dir}: not scenario {scenario.name} as it is now: " + "; ".join(bad[:6])
                       + (f"; … ({len(bad)} in all)" if len(bad) > 6 else "") + "; "
                       + _rerender_hint(scenario, scale, set_dir))
    return write_stamp(scenario, scale, set_dir, "stamp_checked: truth.json equal to the scenario's "
                       f"truth to 1e-9 and {images[0]['file']} re-rendered pixel for pixel")


__all__ = ["StaleSet", "pixel_config", "pixel_hash", "check_stamp", "write_stamp", "render", "clear",
           "stamp_checked"]
