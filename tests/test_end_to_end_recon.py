"""End to end: the simulated rig photographed, then reconstructed by ``photosoil reconstruct``.

The reconstruction gets only the images, a camera file and the lab's config files; the truth
written beside the images is read here, by the test, to judge the result.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from photosoil_lab.cmd_calibrate import write_camera_file
from photosoil_lab.cmd_reconstruct import run as reconstruct
from tests.fakes.clock import SimClock
from tests.fakes.render import render_photo_set
from tests.fakes.world import default_world

CONFIG = Path(__file__).resolve().parents[1] / "config"
SCALE = 0.2


@pytest.fixture(scope="module")
def photo_set(tmp_path_factory):
    clock = SimClock(speed=None)
    world = default_world(clock=clock)
    world.set_pressure_target("cell", 100.0)
    clock.advance(60)
    world.set_platen_rate(1.0)
    clock.advance(4 * 60)          # 4 mm at 1 mm/min: a barrel, before the shear band
    world.set_platen_rate(0.0)
    world.set_valve_open(False)
    d = tmp_path_factory.mktemp("set")
    truth = json.loads(render_photo_set(world, d / "photos", scale=SCALE).read_text())
    camera = world.camera_model().scaled(SCALE)   # a calibrated camera (calibration is tested apart)
    write_camera_file(d / "camera.toml", camera, {"method": "test: the simulated camera's own model"})
    return d, truth


def _run(d: Path, photos: Path, **kw) -> int:
    args = dict(set_dir=photos, camera=d / "camera.toml", targets=CONFIG / "targets.charuco.toml",
                rig=CONFIG / "rig.geometry.sim.toml", out=d / "out", workers=2, no_refine=False)
    args.update(kw)
    return reconstruct(argparse.Namespace(**args))


@pytest.mark.timeout(900)
def test_reconstructed_volume_and_points_match_the_truth(photo_set):
    d, truth = photo_set
    assert _run(d, d / "photos") == 0
    res = json.loads((d / "out" / "result.json").read_text())
    assert sum(im["pose"] is not None for im in res["images"]) == len(truth["images"])
    v, v_true = res["volume"]["soil_mm3"], truth["soil_volume_mm3"]
    print(f"\nvolume {v:.1f} vs truth {v_true:.1f} mm³: {100 * (v / v_true - 1):+.4f} %, "
          f"reported σ {100 * res['volume']['sigma_mm3'] / v_true:.4f} %")
    assert abs(v / v_true - 1) < 5e-4
    err = [np.linalg.norm(np.array(p["xyz"]) - truth["targets"][k]["point"])
           for k, p in res["points"].items() if k.startswith("corner:")]
    rms = float(np.sqrt(np.mean(np.square(err))))
    print(f"membrane corners: {len(err)} resolved, RMS error {1000 * rms:.1f} µm")
    assert len(err) > 150 and rms < 0.03
    import trimesh
    mesh = trimesh.load(d / "out" / "soil.ply")
    assert mesh.is_watertight and abs(mesh.volume / v - 1) < 5e-4


def test_unusable_input_gets_a_clear_error(photo_set, tmp_path, capsys):
    d, truth = photo_set
    few = tmp_path / "few"
    few.mkdir()
    for f in sorted((d / "photos").glob("img_*.png"))[:2]:
        shutil.copy(f, few / f.name)
    assert _run(d, few) == 2
    assert "at least 3" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run(d, empty) == 2
    assert "no images" in capsys.readouterr().err
    # a camera file for another image size
    cam = world_camera = default_world().camera_model()
    write_camera_file(tmp_path / "full.toml", world_camera, {"method": "test"})
    assert _run(d, d / "photos", camera=tmp_path / "full.toml") == 2
    assert "4928×3264" in capsys.readouterr().err
    del cam


def test_a_corrupt_image_is_left_out_with_a_warning(photo_set, tmp_path, capsys):
    d, truth = photo_set
    photos = tmp_path / "photos"
    shutil.copytree(d / "photos", photos)
    (photos / "img_999.png").write_bytes(b"\x89PNG\r\n\x1a\n not really an image")
    assert _run(d, photos, out=tmp_path / "out") == 0
    assert "cannot decode" in capsys.readouterr().err
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert len(res["images"]) == len(truth["images"])


def test_missing_control_targets_and_a_wrong_refractive_index_are_named(photo_set, tmp_path, capsys):
    d, _ = photo_set
    no_control = tmp_path / "targets.toml"
    no_control.write_text("control = []\n"
                          + (CONFIG / "targets.charuco.toml").read_text().split("[[control]]")[0])
    assert _run(d, d / "photos", targets=no_control, out=tmp_path / "a") == 2
    assert "no control markers" in capsys.readouterr().err
    wrong = tmp_path / "rig.toml"
    wrong.write_text((CONFIG / "rig.geometry.sim.toml").read_text().replace("n_water = 1.333", "n_water = 1.40"))
    assert _run(d, d / "photos", rig=wrong, out=tmp_path / "b") == 0
    res = json.loads((tmp_path / "b" / "result.json").read_text())
    assert any(w.startswith("ring_radius") for w in res["diagnostics"]["warnings"])
