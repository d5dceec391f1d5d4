"""A second, independent check of the water points' standard uncertainties.

The triangulation's covariance comes from its own residuals (σ0 a posteriori × (JᵀJ)⁻¹ per
point). A detection error that is consistent across a target's sightings — the same material
point mislocated the same way in every view — moves the 3D point without leaving a residual, so
σ0 cannot see it. On rendered sets (bench_recon, half resolution) membrane corners came out 2–3.6×
their σ while poses and cell contributed nothing (true poses and the true cell changed no figure).

Three corrections, in the order the pipeline applies them:
- ``point_sigma_factor``: a point whose own sightings disagree more than the pooled σ0 gets its
  own factor (never below 1). On the half-resolution sheared sand the 16 ChArUco corners seen by
  only 3–9 rays (near the shear band, where the pattern kinks and many views fail) were 24 µm
  off at 7× their σ, while corners with ≥ 12 rays were 2 µm off at 1.1×.
- ``ring_circle_check``: the pedestal and cap rings are rigid circles; the scatter of their
  markers (centres of four triangulated corners) about the best plane circle, against what
  their σ predict, is the a-posteriori factor of marker corners in water, applied to every
  marker corner there (the rings' and an ArUco membrane's: the same detector through the same
  cell). Factors 1.8–1.9 at half resolution, 2.2–4.3 at quarter.
Measured after the first two (tests/benchmarks/bench_recon.py, RMS(error/σ) of target
corners; half / quarter resolution): ChArUco sheet 1.67 / 1.03 and 0.53 unsheared, ArUco
membrane 1.71 / 0.78, rings 0.70–0.96; before them 2.09, 3.58 and 1.4–3.7.

Tried and not kept, measured: weighting each sighting by an image-noise model fitted to the
residuals against the incidence angle (ChArUco corners: 0.01 px frontal, 0.04–0.06 px in v
beyond 45°) made the rings' corners 2.9 → 1.8 µm RMS but left the membrane's errors as they
were while its σ shrank to a quarter. The membrane's own smoothness (each point's radius against a local
quadratic through its 12 neighbours) gave factors of 0.2–5.5 where the truth said 0.5–2.1 — the
errors are correlated between neighbours and a shear band breaks the smoothness.

Lengths mm. Pure functions on arrays.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from recon.surface import fit_ring


class ScaleCheck(NamedTuple):
    factor: float        # observed / predicted scatter (1 = the σ are right); NaN if not checked
    n: int               # points in the check
    observed_mm: float   # RMS of the observed scatter (per component)
    predicted_mm: float  # RMS of what the σ predict for it


def ring_circle_check(points: np.ndarray, sigma: np.ndarray, min_points: int = 8) -> ScaleCheck:
    """The scatter of a rigid ring's marker centres (N × 3) about their best plane circle against
    their σ (N × 3): factor² = Σ(radial² + out-of-plane²) / Σ(σ_radial² + σ_normal²) · 2N/(2N − 6)
    (a plane circle has 6 parameters)."""
    P = np.asarray(points, float)
    S = np.asarray(sigma, float)
    ok = np.all(np.isfinite(P), 1) & np.all(np.isfinite(S), 1)
    P, S = P[ok], S[ok]
    n = len(P)
    if n < min_points:
        return ScaleCheck(float("nan"), n, float("nan"), float("nan"))
    centre, normal, radius, _ = fit_ring(P)
    rel = P - centre
    h = rel @ normal
    radial = rel - np.outer(h, normal)
    r = np.linalg.norm(radial, axis=1)
    er = radial / r[:, None]
    res2 = (r - radius) ** 2 + h ** 2
    pred2 = ((er * S) ** 2).sum(1) + ((normal * S) ** 2).sum(1)
    observed = float(np.sqrt(res2.sum() / (2 * n - 6)))     # per component
    predicted = float(np.sqrt(pred2.sum() / (2 * n)))
    return ScaleCheck(observed / predicted, n, observed, predicted)


def pooled(checks: list[ScaleCheck]) -> ScaleCheck:
    """One factor from several checks: their observed and predicted variances pooled by count."""
    use = [c for c in checks if np.isfinite(c.factor)]
    if not use:
        return ScaleCheck(float("nan"), 0, float("nan"), float("nan"))
    n = sum(c.n for c in use)
    obs = float(np.sqrt(sum(c.n * c.observed_mm ** 2 for c in use) / n))
    pred = float(np.sqrt(sum(c.n * c.predicted_mm ** 2 for c in use) / n))
    return ScaleCheck(obs / pred, n, obs, pred)


def point_sigma_factor(rms_px: np.ndarray, n_obs: np.ndarray,
                       sigma0_px: float | np.ndarray) -> np.ndarray:
    """max(1, s_i / σ0) per point, s_i² = n_i·rms_i² / (2n_i − 3) its own residual variance per
    image coordinate (``rms_px``: RMS of the 2D residual norms of its ``n_obs`` sightings) and
    σ0 the pooled one (or its kind's: one per point). NaN rows (unresolved) give 1.

    The pooled σ0 fits the well-seen majority; a target seen a few times only, where detection
    is biased (a kinked pattern in a shear band, a grazing view), can disagree with itself more
    than that, and its σ should say so."""
    rms = np.asarray(rms_px, float)
    n = np.asarray(n_obs, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sqrt(rms * rms * n / (2 * n - 3))
        f = np.where(np.isfinite(s) & (n >= 2) & (sigma0_px > 0), s / sigma0_px, 1.0)
    return np.maximum(f, 1.0)


# Standard uncertainty (px) of a detection bias common to all sightings of a target kind, along
# the image direction that moves a point radially: measured against the Fermat projection of the
# truth on 7 rendered sets (tests/benchmarks/bench_detector_bias.py, steel and sheared sand, half
# and quarter resolution): ArUco marker corners (membrane and end rings) −0.017 … +0.012 px, RMS
# 0.0083 over 21 groups of 200–5000 sightings; a ChArUco sheet's X-corners −0.0008 … +0.0006 px
# (RMS 0.0006, 3 sets; 0.001 taken).
DETECTION_BIAS_PX = {"marker": 0.008, "corner": 0.001}


def detection_bias_shift(cov: np.ndarray, n_obs: np.ndarray, sigma_px: float | np.ndarray,
                         direction: np.ndarray, bias_px: float | np.ndarray) -> np.ndarray:
    """The 3D shift (P, 3) mm of each point along ``direction`` (P, 3 unit) from an image bias of
    ``bias_px`` in every one of its ``n_obs`` sightings, at its worst (aligned with the image
    direction that moves the point along ``direction``): by Cauchy–Schwarz on the least-squares
    solution, |dᵀ(JᵀJ)⁻¹Jᵀv| ≤ √(dᵀ(JᵀJ)⁻¹d)·‖v‖ with ‖v‖ = bias·√n; (JᵀJ)⁻¹ = cov / σ0².
    ``cov`` (P, 3, 3) the refinement's point covariance at image noise ``sigma_px`` (one value,
    or one per point).

    A bias shared by every target of a kind moves them all the same way: the volume error it
    makes does not average down with the number of targets, unlike the points' own σ."""
    d = np.asarray(direction, float)
    unit = np.sqrt(np.einsum("pi,pij,pj->p", d, np.asarray(cov, float), d)) / np.asarray(sigma_px, float)
    amp = np.asarray(bias_px, float) * np.sqrt(np.asarray(n_obs, float)) * unit
    return np.where(np.isfinite(amp), amp, 0.0)[:, None] * d
