"""The fake camera's images: backward ray tracing per pixel through the scene.

Per pixel: the pixel centre is undistorted with the true camera model into a ray, traced
(``scene.trace``), and its texture area-sampled over the pixel's footprint (the footprint's
size in texture units comes from the neighbouring pixels on the same surface). Pixels next to
a geometric edge (a change of surface: silhouettes, sticker edges, posts) are supersampled
n × n. Then optics blur, vignetting, sensor noise and 8-bit quantisation. Rows are rendered
in chunks on a process pool (fork), so the whole image uses every core.
"""
from __future__ import annotations

import functools
import json
import os
import threading
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from recon.camera import CameraModel, Pose
from tests.fakes.scene import Scene
from tests.fakes.world_config import RenderConfig
from tests.fakes.frames import rows_times

CHUNK_ROWS = 48
_JOB = None   # (scene, camera, pose, supersample) in forked workers


@functools.lru_cache(maxsize=4)
def _normalized_grid(camera: CameraModel):
    """Undistorted normalised coordinates of every pixel centre (float32, H×W): the same for
    every photo a camera takes, so computed once (and shared with forked workers)."""
    vv, uu = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    xn, yn = camera.pixel_to_normalized(uu, vv, iterations=4)
    return xn.astype(np.float32), yn.astype(np.float32)


def _rays(camera: CameraModel, pose: Pose, u=None, v=None, rows=None):
    """Rays (origin, unit direction; world frame) through pixel positions (u, v), or through
    the centres of pixel ``rows`` (a slice) from the cached grid."""
    if rows is not None:
        gx, gy = _normalized_grid(camera)
        xn, yn = gx[rows].ravel().astype(np.float64), gy[rows].ravel().astype(np.float64)
    else:
        xn, yn = camera.pixel_to_normalized(u, v, iterations=4)
    dc = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
    dc /= np.linalg.norm(dc, axis=-1, keepdims=True)
    d = rows_times(dc, pose.R)          # = (R^T dc^T)^T
    o = np.broadcast_to(pose.centre, d.shape)
    return np.ascontiguousarray(o), d


def _min_abs_diff(x, same, axis):
    """Per-sample |derivative|: the smaller of the forward and backward differences along
    ``axis`` between samples on the same surface (``same`` marks equal forward neighbours)."""
    fwd = np.abs(np.diff(x, axis=axis))
    ok = same
    inf = np.inf
    pad = [(0, 0)] * x.ndim
    pad_f, pad_b = list(pad), list(pad)
    pad_f[axis] = (0, 1)
    pad_b[axis] = (1, 0)
    f = np.pad(np.where(ok, fwd, inf), pad_f, constant_values=inf)
    bk = np.pad(np.where(ok, fwd, inf), pad_b, constant_values=inf)
    d = np.minimum(f, bk)
    return np.where(np.isfinite(d), d, 0.0)


def _footprint(kind, row, a, b):
    """Half-widths (ha, hb) of each sample's footprint in texture units, on sample grids whose
    last two axes are (rows, columns)."""
    key = kind * 100003 + row
    sx = key[..., :, 1:] == key[..., :, :-1]
    sy = key[..., 1:, :] == key[..., :-1, :]
    ha = 0.5 * (_min_abs_diff(a, sx, -1) + _min_abs_diff(a, sy, -2))
    hb = 0.5 * (_min_abs_diff(b, sx, -1) + _min_abs_diff(b, sy, -2))
    return ha, hb


def _render_rows(scene: Scene, camera: CameraModel, pose: Pose, r0: int, r1: int, n_ss: int):
    W = camera.width
    lo, hi = max(r0 - 1, 0), min(r1 + 1, camera.height)
    o, d = _rays(camera, pose, rows=slice(lo, hi))
    kind, row, a, b = scene.trace(o, d)
    shape = (hi - lo, W)
    kind, row, a, b = (x.reshape(shape) for x in (kind, row, a, b))
    ha, hb = _footprint(kind, row, a, b)
    value = scene.shade(kind.ravel(), row.ravel(), a.ravel(), b.ravel(), ha.ravel(), hb.ravel()).reshape(shape)
    # supersample pixels whose 4-neighbourhood sees another kind of surface: a surface
    # boundary crossing a pixel always separates its centre from one of those neighbours
    k = kind
    edge = np.zeros(shape, bool)
    edge[:, 1:] |= k[:, 1:] != k[:, :-1]
    edge[:, :-1] |= k[:, :-1] != k[:, 1:]
    edge[1:] |= k[1:] != k[:-1]
    edge[:-1] |= k[:-1] != k[1:]
    top = r0 - lo
    value, edge = value[top:top + (r1 - r0)], edge[top:top + (r1 - r0)]
    ey, ex = np.nonzero(edge)
    if n_ss > 1 and ey.size:
        off = (np.arange(n_ss) + 0.5) / n_ss - 0.5
        oy, ox = np.meshgrid(off, off, indexing="ij")
        su = (ex[:, None, None] + ox[None]).ravel()
        sv = (ey[:, None, None] + r0 + oy[None]).ravel()
        o2, d2 = _rays(camera, pose, su, sv)
        k2, r2, a2, b2 = scene.trace(o2, d2)
        m = ey.size
        # footprints within each n×n block, so that differences never cross blocks
        ha2, hb2 = _footprint(*(x.reshape(m, n_ss, n_ss) for x in (k2, r2, a2, b2)))
        v2 = scene.shade(k2, r2, a2, b2, ha2.ravel(), hb2.ravel())
        value[ey, ex] = v2.reshape(m, n_ss * n_ss).mean(axis=1)
    return value.astype(np.float32)


def _worker(args):
    r0, r1 = args
    scene, camera, pose, n_ss = _JOB
    return r0, _render_rows(scene, camera, pose, r0, r1, n_ss)


def render_reflectance(scene: Scene, camera: CameraModel, pose: Pose, supersample: int = 4,
                       workers: int = 1) -> np.ndarray:
    """Noise-free reflectance image (H×W float32) of the scene from ``pose``."""
    global _JOB
    chunks = [(r, min(r + CHUNK_ROWS, camera.height)) for r in range(0, camera.height, CHUNK_ROWS)]
    out = np.empty((camera.height, camera.width), np.float32)
    in_threads = threading.active_count() > 1 or threading.current_thread() is not threading.main_thread()
    if workers <= 1 or in_threads or len(chunks) < 2:
        for r0, r1 in chunks:
            out[r0:r1] = _render_rows(scene, camera, pose, r0, r1, supersample)
        return out
    _JOB = (scene, camera, pose, supersample)
    _normalized_grid(camera)   # computed once here, inherited by the forked workers
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("fork")) as pool:
            for r0, block in pool.map(_worker, chunks):
                out[r0:r0 + block.shape[0]] = block
    finally:
        _JOB = None
    return out


def expose(reflectance: np.ndarray, render: RenderConfig, seed: int) -> np.ndarray:
    """Reflectance → 8-bit sensor image: vignetting, optics blur, noise, quantisation."""
    h, w = reflectance.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    dn = (10.0 + 230.0 * reflectance) * (1.0 - 0.12 * r2)
    if render.blur_px > 0:
        dn = cv2.GaussianBlur(dn, (0, 0), render.blur_px)
    rng = np.random.default_rng(seed)
    dn = dn + rng.normal(0.0, render.noise_dn, dn.shape).astype(np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def scene_of(world) -> Scene:
    return Scene(cell=world.cell_geometry(), spec=world.specimen_geometry(), layout=world.layout,
                 cell_mid_z=world.config.cell.mid_z_mm)


def render_view(world, pose: Pose, scale: float, workers: int | None = None, seed: int = 0,
                scene: Scene | None = None) -> np.ndarray:
    """One photo (uint8 H×W) of the world as it is now, from ``pose``, at ``scale`` × full size."""
    if not 0 < scale <= 1:
        raise ValueError(f"scale {scale}: expected 0 < scale ≤ 1")
    rc = world.config.render
    camera = world.camera_model().scaled(scale)
    scene = scene or scene_of(world)
    refl = render_reflectance(scene, camera, pose, rc.supersample,
                              rc.workers if workers is None else workers)
    return expose(refl, rc, seed)


def write_image(path, image: np.ndarray, jpeg_quality: int | None) -> None:
    path = os.fspath(path)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if jpeg_quality else []
    if not cv2.imwrite(path, image, params):
        raise OSError(f"could not write image {path}")


def image_seed(world, station: int) -> int:
    return zlib.crc32(f"{world.config.rig.seed}:{station}:{world.clock.now():.3f}".encode())


def render_photo_set(world, out_dir, scale: float = 0.5, stations=None, jpeg: bool = False,
                     progress=None) -> Path:
    """Render the world as it is now from each station into ``out_dir``; returns truth.json.

    ``stations``: station indices (default: all). ``progress(i, n, seconds)`` after each image.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    all_st = world.stations
    chosen = [all_st[i] for i in (range(len(all_st)) if stations is None else stations)]
    scene = scene_of(world)
    ext = "jpg" if jpeg else "png"
    images = []
    for n, st in enumerate(chosen):
        t0 = time.perf_counter()
        pose = world.camera_pose(st.camera, st.azimuth_deg)
        img = render_view(world, pose, scale, seed=image_seed(world, st.index), scene=scene)
        name = f"img_{st.index:03d}.{ext}"
        write_image(out / name, img, world.config.render.jpeg_quality if jpeg else None)
        images.append({"file": name, "station": st.index, "camera": st.camera,
                       "azimuth_deg": st.azimuth_deg, "R": pose.R.tolist(), "t": pose.t.tolist()})
        if progress:
            progress(n + 1, len(chosen), time.perf_counter() - t0)
    from tests.fakes.truth import photo_set_truth
    truth = photo_set_truth(world, images, scale)
    path = out / "truth.json"
    path.write_text(json.dumps(truth, indent=1))
    return path
