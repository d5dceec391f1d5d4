"""The one place in recon that touches files: photo sets in, results and meshes out.

Decoding and detection run together in a process pool (one image per task), so both cores
work on the part of the reconstruction that dominates its time.
"""
from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from recon.observations import ImageDetections
from recon.targets import TargetLayout

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


class PhotoSetError(ValueError):
    """A photo set that cannot be reconstructed, with the reason."""


@dataclass(frozen=True)
class ImageRead:
    index: int
    path: str
    detections: ImageDetections | None
    error: str | None = None


def list_images(set_dir: str | Path) -> list[Path]:
    """Image files of a photo set, in name order (truth and results beside them are ignored)."""
    d = Path(set_dir)
    if not d.is_dir():
        raise PhotoSetError(f"{d}: not a directory of photos")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise PhotoSetError(f"{d}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def read_gray(path: str | Path) -> np.ndarray:
    img = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise PhotoSetError(f"{path}: cannot decode the image (corrupt or not an image)")
    return img


def _read_and_detect(args) -> ImageRead:
    index, path, layout = args
    from recon.detect import detect_image
    cv2.setNumThreads(1)   # one image per process: OpenCV's own threads would oversubscribe
    try:
        img = read_gray(path)
    except PhotoSetError as exc:
        return ImageRead(index, str(path), None, str(exc))
    return ImageRead(index, str(path), detect_image(img, layout, image_index=index))


def detection_pool(workers: int = 2) -> ProcessPoolExecutor:
    """A process pool for ``detect_photo_set`` that a caller keeps across photo sets (the
    service, one per test): each worker's start-up (interpreter, numpy, OpenCV, the compiled
    edge loops: ~1 s) is then paid once, not per set."""
    # spawn, not fork: a forked child inherits OpenCV's thread pool in a broken state and can
    # hang in its first parallel call (the parent may have used cv2 already)
    return ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))


def detect_photo_set(paths: list[Path], layout: TargetLayout, workers: int = 2,
                     progress=None, pool: ProcessPoolExecutor | None = None) -> list[ImageRead]:
    """Decode and detect every image; ``progress(done, total)`` after each. ``pool``: a
    ``detection_pool`` to use (default: one of ``workers`` processes for this call only)."""
    jobs = [(i, p, layout) for i, p in enumerate(paths)]
    out: list[ImageRead] = []
    if pool is None and (workers <= 1 or len(jobs) < 2):
        for j in jobs:
            out.append(_read_and_detect(j))
            if progress:
                progress(len(out), len(jobs))
        return out
    own = pool is None
    pool = detection_pool(workers) if own else pool
    try:
        for r in pool.map(_read_and_detect, jobs, chunksize=1):
            out.append(r)
            if progress:
                progress(len(out), len(jobs))
    finally:
        if own:
            pool.shutdown()
    return out


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_json(path: str | Path, data: dict) -> None:
    """Write atomically (a crash never leaves half a result)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(data), indent=1))
    os.replace(tmp, path)


def write_mesh(path: str | Path, mesh) -> None:
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    mesh.export(os.fspath(tmp))
    os.replace(tmp, path)
