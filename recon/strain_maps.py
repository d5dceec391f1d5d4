"""Images of local strains: maps on the unrolled membrane and a 3D view of the targets
(cv2 only, BGR uint8). The fields come from ``recon.strain.local_strains``."""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from recon.strain import StrainField


def _diverging_lut() -> np.ndarray:
    """256 BGR colours: blue (negative) – white (0) – red (positive)."""
    x = np.linspace(-1, 1, 256)
    knots = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    bgr = np.array([[100, 20, 5], [220, 140, 60], [250, 250, 250], [60, 120, 230], [20, 10, 120]], float)
    return np.stack([np.interp(x, knots, bgr[:, c]) for c in range(3)], axis=1).astype(np.uint8)


LUT = _diverging_lut()
NAN_BGR = (160, 160, 160)


def _colours(values: np.ndarray, limit: float) -> np.ndarray:
    idx = np.clip(np.round((np.nan_to_num(values) / limit + 1) * 127.5), 0, 255).astype(int)
    out = LUT[idx]
    out[~np.isfinite(values)] = NAN_BGR
    return out


def _limit(values: np.ndarray) -> float:
    v = np.abs(values[np.isfinite(values)])
    lim = float(np.percentile(v, 99.5)) if v.size else 0.0
    return lim if lim > 0 else 1e-3


def _fmt(v: float, limit: float) -> str:
    return f"{v:.3f}" if limit >= 0.01 else f"{v:.1e}"


def _colour_bar(img: np.ndarray, x0: int, y0: int, h: int, limit: float, label: str) -> None:
    ramp = np.linspace(limit, -limit, h)
    img[y0:y0 + h, x0:x0 + 18] = _colours(ramp, limit)[:, None, :]
    cv2.rectangle(img, (x0, y0), (x0 + 18, y0 + h - 1), (0, 0, 0), 1)
    for v in np.linspace(limit, -limit, 5):
        y = int(round(y0 + (limit - v) / (2 * limit) * (h - 1)))
        cv2.line(img, (x0 + 18, y), (x0 + 23, y), (0, 0, 0), 1)
        cv2.putText(img, _fmt(v, limit), (x0 + 26, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(img, label, (x0 - 4, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def strain_map_image(field: StrainField, which: str = "vertical", width_px=900) -> np.ndarray:
    """BGR uint8 heat map of one component on the unrolled reference surface (θ across, z up),
    with axis ticks (°, mm), a symmetric colour bar and a title. NaN (outside the hull) is grey."""
    if which not in ("vertical", "circumferential", "shear"):
        raise ValueError(f"which = {which!r}: expected 'vertical', 'circumferential' or 'shear'")
    values = np.asarray(getattr(field, which), float)
    left, right, top, bottom = 60, 120, 44, 46
    pw = max(int(width_px) - left - right, 50)
    z_span = float(field.z_mm[-1] - field.z_mm[0]) or 1.0
    circ = 2 * np.pi * field.radius_mm if np.isfinite(field.radius_mm) else 2.0 * z_span
    ph = max(int(round(pw * z_span / circ)), 40)
    img = np.full((top + ph + bottom, left + pw + right, 3), 255, np.uint8)
    limit = _limit(values)

    # Normalised-convolution upsampling: smooth inside, no bleeding of the NaN region.
    finite = np.isfinite(values)
    flipped_v = np.where(finite, values, 0.0)[::-1].astype(np.float32)
    flipped_m = finite[::-1].astype(np.float32)
    n_z, n_t = values.shape
    # pad θ periodically so the seam interpolates across
    pv = np.concatenate([flipped_v[:, -1:], flipped_v, flipped_v[:, :1]], axis=1)
    pm = np.concatenate([flipped_m[:, -1:], flipped_m, flipped_m[:, :1]], axis=1)
    scale_x = pw / n_t
    big_w = int(round(pw + 2 * scale_x))
    up_v = cv2.resize(pv, (big_w, ph), interpolation=cv2.INTER_LINEAR)
    up_m = cv2.resize(pm, (big_w, ph), interpolation=cv2.INTER_LINEAR)
    off = int(round(scale_x))
    up_v, up_m = up_v[:, off:off + pw], up_m[:, off:off + pw]
    mask_near = cv2.resize(flipped_m, (pw, ph), interpolation=cv2.INTER_NEAREST) > 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        up = np.where(mask_near & (up_m > 1e-3), up_v / up_m, np.nan)
    img[top:top + ph, left:left + pw] = _colours(up, limit)
    cv2.rectangle(img, (left - 1, top - 1), (left + pw, top + ph), (0, 0, 0), 1)

    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    t_lo, t_hi = 0.0, 360.0
    for t in range(0, 361, 45):
        x = int(round(left + (t - t_lo) / (t_hi - t_lo) * (pw - 1)))
        cv2.line(img, (x, top + ph), (x, top + ph + 5), black, 1)
        cv2.putText(img, f"{t}", (x - 10, top + ph + 20), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(img, "azimuth on the unstretched membrane (deg)", (left + pw // 2 - 150, top + ph + 38),
                font, 0.45, black, 1, cv2.LINE_AA)
    z0, z1 = float(field.z_mm[0]), float(field.z_mm[-1])
    for z in np.arange(np.ceil(z0 / 20) * 20, z1 + 1e-9, 20):
        y = int(round(top + (z1 - z) / max(z1 - z0, 1e-9) * (ph - 1)))
        cv2.line(img, (left - 6, y), (left - 1, y), black, 1)
        cv2.putText(img, f"{z:.0f}", (left - 34, y + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(img, "Z mm", (4, top - 8), font, 0.4, black, 1, cv2.LINE_AA)
    label = {"vertical": "E_zz", "circumferential": "E_tt", "shear": "E_tz"}[which]
    if field.measure == "engineering":
        label = {"vertical": "eps_z", "circumferential": "eps_t", "shear": "gamma"}[which]
    cv2.putText(img, f"{which} strain ({field.measure}), |max| {np.nanmax(np.abs(values)) if finite.any() else 0:.4f}",
                (left, 24), font, 0.55, black, 1, cv2.LINE_AA)
    _colour_bar(img, left + pw + 16, top + 14, max(ph - 20, 30), limit, label)
    return img


def shape_image(points: dict[str, np.ndarray], values: dict[str, float] | None = None, size_px=700,
                view_deg: tuple[float, float] = (30.0, 15.0)) -> np.ndarray:
    """BGR uint8 orthographic view of 3D points (global mm, z up) from ``view_deg`` = (azimuth,
    elevation), far points drawn first; coloured by ``values`` (diverging, symmetric colour bar)
    or, without values, by depth (near = dark)."""
    keys = list(points)
    if not keys:
        raise ValueError("shape_image: no points")
    P = np.concatenate([np.asarray(points[k], float).reshape(-1, 3) for k in keys])
    owner = np.concatenate([[i] * np.asarray(points[k]).reshape(-1, 3).shape[0] for i, k in enumerate(keys)])
    az, el = np.deg2rad(view_deg[0]), np.deg2rad(view_deg[1])
    toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # to the viewer
    right = np.array([-np.sin(az), np.cos(az), 0.0])
    up = np.cross(toward, right)
    c = P.mean(axis=0)
    u, v, depth = (P - c) @ right, (P - c) @ up, (P - c) @ toward
    size = int(size_px)
    bar = 110 if values is not None else 0
    img = np.full((size, size + bar, 3), 255, np.uint8)
    span = max(np.ptp(u), np.ptp(v), 1e-9)
    s = 0.85 * size / span
    px = np.round(size / 2 + s * u).astype(int)
    py = np.round(size / 2 - s * v).astype(int)
    rad = max(2, size // 140)
    if values is not None:
        val = np.array([values.get(keys[i], np.nan) for i in owner], float)
        limit = _limit(val)
        col = _colours(val, limit)
    else:
        g = np.clip((depth - depth.min()) / max(np.ptp(depth), 1e-9), 0, 1)
        shade = np.round(200 - 170 * g).astype(np.uint8)
        col = np.stack([shade, shade * 0 + 90, 255 - shade], axis=1).astype(np.uint8)
    for i in np.argsort(depth):
        cv2.circle(img, (int(px[i]), int(py[i])), rad, tuple(int(x) for x in col[i]), -1, cv2.LINE_AA)
        cv2.circle(img, (int(px[i]), int(py[i])), rad, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, f"view az {view_deg[0]:.0f} deg, el {view_deg[1]:.0f} deg; z up; {len(P)} points",
                (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    L = 0.12 * size
    o = (40, size - 40)
    for vec, name in ((np.array([1.0, 0, 0]), "x"), (np.array([0, 1.0, 0]), "y"), (np.array([0, 0, 1.0]), "z")):
        e = (int(round(o[0] + L * vec @ right)), int(round(o[1] - L * vec @ up)))
        cv2.arrowedLine(img, o, e, (0, 0, 0), 1, cv2.LINE_AA, tipLength=0.15)
        cv2.putText(img, name, (e[0] + 3, e[1] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if values is not None:
        _colour_bar(img, size + 16, 60, size - 120, limit, "value")
    return img
