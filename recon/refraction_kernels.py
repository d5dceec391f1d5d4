"""The forward model's per-sighting Newton iteration, compiled (numba).

``refraction.project_through_cell`` finds, for each water point P and camera centre C, the
tangent coordinates (u, v) of the in-air direction d = unit(d0 + u e1 + v e2) whose trace
through both walls passes through P (the miss g = Eᵀ (I − w wᵀ)(P − Q_in) = 0). On a photo
set's few thousand sightings the array version paid numpy's cost per operation on every trace;
here each sighting runs its own Newton iteration to convergence, with the same trace
(``refraction._trace_T``: nearest positive root of the ray–quadric quadratic, vector Snell,
the tube's height range), the same forward-difference 2×2 Jacobian (step 1e-7) kept until the
direction has moved 1e-5 rad (chord Newton), the same backtracking (up to 6 halvings of a step that does not reduce |g|) and the
same acceptance (converged, transmitted, point ahead of the water ray). Local cell frame, mm.

``cache=True``: compiled once per machine into __pycache__. ``newton_rays`` spreads runs of
sightings over numba's threads (``parallel=True``): after detection the process pool's cores are
idle, and the refinement and the rig sensitivities trace every sighting 11 times (0.165 →
0.11 s on the 48-image full-resolution set, 2 cores; results bit-identical).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_NAN = math.nan


@njit(cache=True, error_model="numpy")
def _intersect(ox, oy, oz, dx, dy, dz, A, B, C):
    """Nearest t > 0 of o + t d on x² + y² = A z² + B z + C (NaN where the ray misses)."""
    a = dx * dx + dy * dy - A * dz * dz
    b = 2.0 * (ox * dx + oy * dy) - (2.0 * A * oz + B) * dz
    c = ox * ox + oy * oy - (A * oz + B) * oz - C
    disc = b * b - 4.0 * a * c
    q = -0.5 * (b + math.copysign(math.sqrt(disc), b)) if disc >= 0 else _NAN
    if abs(a) < 1e-14:
        t1, t2 = -c / b, _NAN
    else:
        t1, t2 = q / a, c / q
    t1 = t1 if t1 > 0.0 else math.inf
    t2 = t2 if t2 > 0.0 else math.inf
    t = min(t1, t2)
    return t if (disc >= 0 and math.isfinite(t)) else _NAN


@njit(cache=True, error_model="numpy")
def _refract(ix, iy, iz, x, y, z, A, B, eta):
    """Unit refracted direction at the wall point (x, y, z) (normal from the quadric's
    gradient), NaN on total internal reflection."""
    nx, ny, nz = 2.0 * x, 2.0 * y, -(2.0 * A * z + B)
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx, ny, nz = nx / nn, ny / nn, nz / nn
    cos_i = -(ix * nx + iy * ny + iz * nz)
    sgn = -1.0 if cos_i < 0 else 1.0
    cos_i = abs(cos_i)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    if not k >= 0:
        return _NAN, _NAN, _NAN
    f = sgn * (eta * cos_i - math.sqrt(k))
    rx, ry, rz = eta * ix + f * nx, eta * iy + f * ny, eta * iz + f * nz
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    return rx / rn, ry / rn, rz / rn


@njit(cache=True, error_model="numpy")
def _in_range(x, y, z, walls):
    if walls[10] == 0.0:
        return True
    zg = walls[6] * x + walls[7] * y + walls[8] * z + walls[9]
    return walls[11] <= zg <= walls[12]


@njit(cache=True, error_model="numpy")
def _miss(k, u, v, P, Cc, d0, e1, e2, walls, out):
    """Trace sighting k along unit(d0 + u e1 + v e2); out = (g1, g2, outer xyz, inner xyz,
    water dir xyz, valid). ``walls``: outer A, B, C, inner A, B, C, the rotation's third row
    and the centre's height (global z), range flag, z_lo, z_hi, n_air, n_acrylic, n_water."""
    dx = d0[0, k] + u * e1[0, k] + v * e2[0, k]
    dy = d0[1, k] + u * e1[1, k] + v * e2[1, k]
    dz = d0[2, k] + u * e1[2, k] + v * e2[2, k]
    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / dn, dy / dn, dz / dn
    ox, oy, oz = Cc[0, k], Cc[1, k], Cc[2, k]
    Ao, Bo, Co, Ai, Bi, Ci = walls[0], walls[1], walls[2], walls[3], walls[4], walls[5]
    ok = True
    t1 = _intersect(ox, oy, oz, dx, dy, dz, Ao, Bo, Co)
    ok &= math.isfinite(t1) and ox * ox + oy * oy > (Ao * oz + Bo) * oz + Co
    x1, y1, z1 = ox + t1 * dx, oy + t1 * dy, oz + t1 * dz
    ok &= _in_range(x1, y1, z1, walls)
    ax, ay, az = _refract(dx, dy, dz, x1, y1, z1, Ao, Bo, walls[13] / walls[14])
    ok &= math.isfinite(ax)
    t2 = _intersect(x1, y1, z1, ax, ay, az, Ai, Bi, Ci)
    x2, y2, z2 = x1 + t2 * ax, y1 + t2 * ay, z1 + t2 * az
    ok &= math.isfinite(t2) and _in_range(x2, y2, z2, walls)
    wx, wy, wz = _refract(ax, ay, az, x2, y2, z2, Ai, Bi, walls[14] / walls[15])
    ok &= math.isfinite(wx)
    mx, my, mz = P[0, k] - x2, P[1, k] - y2, P[2, k] - z2
    mw = mx * wx + my * wy + mz * wz
    mx, my, mz = mx - mw * wx, my - mw * wy, mz - mw * wz
    out[0] = mx * e1[0, k] + my * e1[1, k] + mz * e1[2, k]
    out[1] = mx * e2[0, k] + my * e2[1, k] + mz * e2[2, k]
    out[2], out[3], out[4] = x1, y1, z1
    out[5], out[6], out[7] = x2, y2, z2
    out[8], out[9], out[10] = wx, wy, wz
    out[11] = 1.0 if ok else 0.0


@njit(cache=True, error_model="numpy")
def _jacobian(k, u, v, g1, g2, P, Cc, d0, e1, e2, walls, h, tmp):
    _miss(k, u + h, v, P, Cc, d0, e1, e2, walls, tmp)
    a, c = (tmp[0] - g1) / h, (tmp[1] - g2) / h
    _miss(k, u, v + h, P, Cc, d0, e1, e2, walls, tmp)
    return a, (tmp[0] - g1) / h, c, (tmp[1] - g2) / h


@njit(cache=True, error_model="numpy")
def _newton_one(k, P, Cc, d0, e1, e2, inside, walls, tol, max_iterations, h, reuse,
                with_jacobian, accept, uv, g, outer, inner, water, valid, Jm, cur, new, tmp):
    """Sighting k of ``newton_rays``, into its column of the outputs (``cur``, ``new``,
    ``tmp``: scratch of 12)."""
    u, v = 0.0, 0.0
    _miss(k, u, v, P, Cc, d0, e1, e2, walls, cur)
    active = inside[k] and cur[11] > 0
    uJ, vJ = math.inf, math.inf
    a = b = c = d = 0.0
    for _ in range(max_iterations):
        if not (active and max(abs(cur[0]), abs(cur[1])) > tol):
            break
        if max(abs(u - uJ), abs(v - vJ)) > reuse:
            a, b, c, d = _jacobian(k, u, v, cur[0], cur[1], P, Cc, d0, e1, e2, walls, h, tmp)
            uJ, vJ = u, v
        det = a * d - b * c
        su = -(d * cur[0] - b * cur[1]) / det
        sv = -(-c * cur[0] + a * cur[1]) / det
        if not (math.isfinite(su) and math.isfinite(sv)):
            active = False
            break
        g_old = math.hypot(cur[0], cur[1])
        lam = 1.0
        _miss(k, u + su, v + sv, P, Cc, d0, e1, e2, walls, new)
        for _ in range(6):      # backtrack where the step does not reduce the miss
            if math.hypot(new[0], new[1]) <= g_old:
                break
            lam *= 0.5
            _miss(k, u + lam * su, v + lam * sv, P, Cc, d0, e1, e2, walls, new)
        u, v = u + lam * su, v + lam * sv
        cur[:] = new
        if not cur[11] > 0:
            active = False
    uv[0, k], uv[1, k] = u, v
    g[0, k], g[1, k] = cur[0], cur[1]
    for j in range(3):
        outer[j, k], inner[j, k], water[j, k] = cur[2 + j], cur[5 + j], cur[8 + j]
    ahead = ((P[0, k] - cur[5]) * cur[8] + (P[1, k] - cur[6]) * cur[9]
             + (P[2, k] - cur[7]) * cur[10]) > 0
    valid[k] = active and cur[11] > 0 and ahead and math.hypot(cur[0], cur[1]) < accept
    if with_jacobian and valid[k]:
        if max(abs(u - uJ), abs(v - vJ)) > 0.1 * reuse:
            a, b, c, d = _jacobian(k, u, v, cur[0], cur[1], P, Cc, d0, e1, e2, walls, h, tmp)
        Jm[0, k], Jm[1, k], Jm[2, k], Jm[3, k] = a, b, c, d


CHUNKS = 16     # sightings are split into this many runs, spread over numba's threads


@njit(cache=True, error_model="numpy", parallel=True)
def newton_rays(P, Cc, d0, e1, e2, inside, walls, tol, max_iterations, h, reuse, with_jacobian):
    """Per sighting (columns of the (3, N) arrays): the tangent coordinates (2, N), the final
    miss (2, N), the outer and inner wall points and the water direction of the final trace
    (3, N each), valid (N,) and the miss's Jacobian at the solution (4, N: J11, J12, J21, J22;
    zero unless ``with_jacobian``). The Jacobian is kept (chord Newton) until the direction has
    moved more than ``reuse`` rad from where it was taken (0.1 ``reuse`` for the one returned).
    Sightings are independent: runs of them go to numba's threads (the main process's cores
    are idle after detection); each sighting's arithmetic is the same on any thread."""
    N = P.shape[1]
    uv = np.zeros((2, N))
    g = np.empty((2, N))
    outer = np.empty((3, N))
    inner = np.empty((3, N))
    water = np.empty((3, N))
    valid = np.zeros(N, np.bool_)
    Jm = np.zeros((4, N))
    accept = max(1e3 * tol, 1e-6)
    n_runs = min(CHUNKS, N)
    for c in prange(n_runs):
        cur = np.empty(12)
        new = np.empty(12)
        tmp = np.empty(12)
        for k in range(c * N // n_runs, (c + 1) * N // n_runs):
            _newton_one(k, P, Cc, d0, e1, e2, inside, walls, tol, max_iterations, h, reuse,
                        with_jacobian, accept, uv, g, outer, inner, water, valid, Jm, cur, new, tmp)
    return uv, g, outer, inner, water, valid, Jm
