"""Simulated soil specimens: the constitutive truth behind the simulated triaxial world.

Deterministic, cheap, step-size-independent models that a simulated load frame, pressure
controllers and valve drive through one call, ``advance``:

- ``DrainedSand`` — model (a): saturated dense fine sand (Ottawa-like) in drained shearing, the
  paper's sand test (71 × 137 mm, 100 kPa confining, 1 mm/min, valve shut while photographing).
- ``UnsaturatedSoil`` — model (b): a silt / clayey sand under axis translation (pore-air and
  pore-water pressures set separately), with suction equalisation over hours, consolidation under
  net stress over tens of minutes and slow drained shearing at constant suction.
- ``RigidSpecimen`` — the paper's stainless-steel cylinder (§5.3.1): at 600 kPa its volumetric
  strain is < 1e-5, so it is taken as exactly rigid: no strain, no volume change, no flow.

Units: pressures kPa, lengths mm, volumes mm³, time s. Strains are dimensionless fractions.
Sign conventions: axial strain ε_a = ΔH/H0 with shortening positive; volumetric strain
ε_v = ΔV/V0 with DILATION POSITIVE; water volume change is the cumulative water that has flowed
INTO the specimen (negative = expelled). Grains and water are incompressible.

What is deliberately simple (the fakes need plausible, repeatable truth, not research models):

- Axial strain is the platen's shortening only; isotropic elastic strain does not move the platen.
- Shearing with the drainage valve shut is treated as undrained at constant volume: the volume
  change the soil "wants" is withheld (as excess pore pressure, which is not modelled) and
  released when the valve reopens, with a short (sand) or the consolidation (unsaturated) time
  constant. The deviator keeps following the drained curve.
- Shear-induced volume change is driven by the largest axial strain reached (it is irreversible);
  unloading follows a stiff elastic line on the deviator and changes no volume.
- ``peak_axial_strain`` is the analytic strain of the deviator's maximum on the current curve,
  recorded once the specimen passes it, so it does not depend on the caller's step size.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

P_ATM_KPA = 101.325  # reference pressure for stress normalisation (Janbu, logarithms), kPa


def _softplus(x: float) -> float:
    """ln(1 + eˣ), overflow-safe."""
    return x + math.log1p(math.exp(-x)) if x > 0 else math.log1p(math.exp(x))


def _check_finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"soil.advance: {name}={v!r} is not a finite number")


def van_genuchten_sr(suction_kPa: float, alpha_per_kPa: float, n: float, m: float,
                     residual_sr: float) -> float:
    """Degree of saturation from van Genuchten's water-retention curve.

    S_r(s) = S_res + (1 − S_res) · [1 + (α·s)ⁿ]^(−m)      (s in kPa, α in 1/kPa; S_r = 1 for s ≤ 0)
    """
    if suction_kPa <= 0.0:
        return 1.0
    return residual_sr + (1.0 - residual_sr) * (1.0 + (alpha_per_kPa * suction_kPa) ** n) ** (-m)


def _sargin(x: float, a: float, d: float) -> float:
    """Normalised peaked stress-strain curve y(x) = (A·x + (D−1)·x²) / (1 + (A−2)·x + D·x²).

    A rational generalisation of the Kondner–Duncan hyperbola: y(0) = 0, dy/dx(0) = A (the
    initial modulus in normalised units), single maximum y = 1 at x = 1 (dy/dx = 0 there), and
    y → (D−1)/D as x → ∞ (the residual-to-peak ratio).
    """
    return (a * x + (d - 1.0) * x * x) / (1.0 + (a - 2.0) * x + d * x * x)


class _Specimen:
    """Geometry and read-only state common to both models."""

    def __init__(self, height_mm: float, diameter_mm: float, void_ratio0: float) -> None:
        if not (height_mm > 0 and diameter_mm > 0):
            raise ValueError(f"specimen {height_mm} × {diameter_mm} mm: height and diameter must be > 0")
        self._h0 = float(height_mm)
        self._d0 = float(diameter_mm)
        self._v0 = math.pi / 4.0 * self._d0 ** 2 * self._h0
        self._e0 = float(void_ratio0)
        self._axial_mm = 0.0          # platen shortening since the start, mm
        self._eps_a_max = 0.0         # largest axial strain reached (drives irreversible strains)
        self._eps_v = 0.0             # ΔV/V0, dilation positive
        self._water_mm3 = 0.0         # cumulative water into the specimen, mm³
        self._q = 0.0                 # deviator, kPa
        self._peak: float | None = None
        self._slip_mm = 0.0

    # -- initial geometry -------------------------------------------------------------------
    @property
    def suction_kPa(self) -> float:
        return 0.0   # saturated / dry: overridden by UnsaturatedSoil

    @property
    def degree_of_saturation(self) -> float:
        return 1.0

    @property
    def height0_mm(self) -> float:
        return self._h0

    @property
    def diameter0_mm(self) -> float:
        return self._d0

    @property
    def volume0_mm3(self) -> float:
        """V0 = π/4 · D0² · H0, mm³."""
        return self._v0

    # -- state ------------------------------------------------------------------------------
    @property
    def axial_strain(self) -> float:
        """ε_a = ΔH/H0, shortening positive."""
        return self._axial_mm / self._h0

    @property
    def volumetric_strain(self) -> float:
        """ε_v = ΔV/V0 of the soil specimen, dilation positive."""
        return self._eps_v

    @property
    def volume_mm3(self) -> float:
        return self._v0 * (1.0 + self._eps_v)

    @property
    def water_volume_change_mm3(self) -> float:
        """Cumulative water that has flowed into the specimen, mm³ (negative = expelled)."""
        return self._water_mm3

    @property
    def deviator_kPa(self) -> float:
        """q = σ1 − σ3, kPa."""
        return self._q

    @property
    def void_ratio(self) -> float:
        """e = (1 + e0)(1 + ε_v) − 1 (the solids' volume V_s = V0/(1 + e0) is constant)."""
        return (1.0 + self._e0) * (1.0 + self._eps_v) - 1.0

    @property
    def peak_axial_strain(self) -> float | None:
        """Axial strain at which the deviator peaked; None until the specimen has passed it."""
        return self._peak

    @property
    def post_peak_slip_mm(self) -> float:
        """Slip along the shear band, mm: slip_ratio · H0 · (ε_a,max − ε_peak), 0 before the peak."""
        return self._slip_mm

    @property
    def solids_volume_mm3(self) -> float:
        return self._v0 / (1.0 + self._e0)

    def _move_platen(self, d_axial_mm: float) -> None:
        self._axial_mm += d_axial_mm
        self._eps_a_max = max(self._eps_a_max, self.axial_strain)

    def _unloaded_deviator(self, q_at_max: float, e_ur_kPa: float) -> float:
        """q on the elastic unload/reload line below ε_a,max: q(ε_a,max) − E_ur·(ε_a,max − ε_a) ≥ 0."""
        return max(0.0, q_at_max - e_ur_kPa * (self._eps_a_max - self.axial_strain))

    def _record_peak(self, eps_peak: float, slip_ratio: float) -> None:
        if self._peak is None and self._eps_a_max > eps_peak:
            self._peak = eps_peak
        if self._peak is not None:
            self._slip_mm = slip_ratio * self._h0 * max(0.0, self._eps_a_max - self._peak)


# =============================================================================================
# (a) saturated drained sand
# =============================================================================================

@dataclass(frozen=True)
class SandParams:
    """Dense fine sand, Ottawa-like. Stresses kPa, strains fractions, time s.

    Stress–strain (σ3' = cell − pore water, clamped ≥ 0):
        q_peak  = σ3' · (K_p − 1),  K_p = (1 + sin φ_p)/(1 − sin φ_p)           kPa
        q_res   = σ3' · (K_r − 1),  K_r from φ_r                                kPa
        ε_peak  = peak_strain_ref · (σ3'/p_ref)^peak_strain_exponent
        E_i     = modulus_number · p_atm · (σ3'/p_atm)^modulus_exponent          kPa (Janbu)
        q(ε)    = q_peak · y(x),  x = ε/ε_peak before the peak,
                  x = 1 + softening_rate·(ε/ε_peak − 1) after it (C¹ at the peak),
        y       = Sargin curve with A = E_i·ε_peak/q_peak, D = 1/(1 − q_res/q_peak).
    Volume (dilatancy rate goes −d0 → +d_max → 0, integrated in closed form with softplus σ):
        ε_v,shear(ε) = −d0·ε + (d0 + d_max)·w1·[σ((ε−ε1)/w1) − σ(−ε1/w1)]
                             − d_max·w2·[σ((ε−ε2)/w2) − σ(−ε2/w2)]
        with ε, ε1, w1, ε2, w2 all scaled by ε_peak/peak_strain_ref, and
        d_max scaled by min(2, (σ3'/p_ref)^−dilatancy_stress_exponent) (denser response at low σ3').
        ε_v,elastic = −(σ3' − reference_effective_stress)/bulk_modulus.
    At 100 kPa this gives a minimum ε_v ≈ −0.30 % at ε_a ≈ 1.75 %, ε_v ≈ 0 near 3.3 %,
    ≈ +3.0 % at 11 % and a critical-state plateau ≈ +3.7 %.
    """
    void_ratio0: float = 0.56                    # dense Ottawa fine sand (e_min ≈ 0.50, e_max ≈ 0.78)
    reference_effective_stress_kPa: float = 100.0  # σ3' at which H0, D0 are the specimen's size
    friction_angle_peak_deg: float = 40.0
    friction_angle_residual_deg: float = 32.0
    peak_strain_ref: float = 0.035               # ε_a at peak at σ3' = p_ref
    peak_strain_exponent: float = 0.3
    p_ref_kPa: float = 100.0
    modulus_number: float = 600.0                # E_i ≈ 60 MPa at 100 kPa
    modulus_exponent: float = 0.5
    softening_rate: float = 2.5                  # post-peak stretch of the Sargin curve
    unload_modulus_factor: float = 3.0           # E_ur = factor · E_i
    bulk_modulus_kPa: float = 50_000.0           # isotropic elastic K (drained only)
    contraction_rate: float = 0.30               # d0: initial −dε_v/dε_a (elastic, ν ≈ 0.35)
    dilation_rate: float = 0.55                  # d_max at p_ref
    dilation_onset_strain: float = 0.021         # ε1
    dilation_onset_width: float = 0.007          # w1
    critical_state_strain: float = 0.10          # ε2, where dilation dies out
    critical_state_width: float = 0.025          # w2
    dilatancy_stress_exponent: float = 0.15
    drainage_time_constant_s: float = 5.0        # excess pore pressure dissipation after reopening
    slip_ratio: float = 0.5                      # band slip per mm of post-peak shortening


class DrainedSand(_Specimen):
    """Model (a): saturated sand, drained triaxial compression, valve shut while photographing.

    Saturated with incompressible grains and water, so every mm³ of volume change is a mm³ of
    water: water_volume_change_mm3 = V0 · ε_v, always. With the valve open the volume follows
    ε_v = ε_v,shear(ε_a,max; σ3') + ε_v,elastic(σ3') − δ, where the withheld strain δ (built up
    while the valve was shut) decays as δ ← δ·exp(−dt/τ_d). With the valve shut every change of
    the drained target is added to δ, so neither the volume nor the water changes.
    Every update is closed-form, so results do not depend on how a history is split into calls.
    """

    def __init__(self, height_mm: float = 137.0, diameter_mm: float = 71.0,
                 params: SandParams = SandParams()) -> None:
        super().__init__(height_mm, diameter_mm, params.void_ratio0)
        self.params = params
        self._withheld = 0.0                                  # δ, strain
        sig_ref = params.reference_effective_stress_kPa
        self._target = self._drained_target(0.0, sig_ref)    # = 0: V0 is the volume at σ3'_ref

    # -- constitutive curves ----------------------------------------------------------------
    def peak_strain(self, sigma3_eff_kPa: float) -> float:
        """ε_peak = peak_strain_ref · (σ3'/p_ref)^b (σ3' floored at 1 kPa)."""
        p = self.params
        return p.peak_strain_ref * (max(sigma3_eff_kPa, 1.0) / p.p_ref_kPa) ** p.peak_strain_exponent

    def drained_deviator(self, eps_a: float, sigma3_eff_kPa: float) -> float:
        """q(ε_a; σ3') on first loading, kPa (see SandParams)."""
        p = self.params
        s3 = max(sigma3_eff_kPa, 0.0)
        if eps_a <= 0.0 or s3 <= 0.0:
            return 0.0
        sp, sr = math.sin(math.radians(p.friction_angle_peak_deg)), math.sin(math.radians(p.friction_angle_residual_deg))
        q_peak = s3 * ((1 + sp) / (1 - sp) - 1.0)
        q_res = s3 * ((1 + sr) / (1 - sr) - 1.0)
        eps_p = self.peak_strain(s3)
        e_i = p.modulus_number * P_ATM_KPA * (s3 / P_ATM_KPA) ** p.modulus_exponent
        a = e_i * eps_p / q_peak
        d = 1.0 / (1.0 - min(q_res / q_peak, 0.99))
        x = eps_a / eps_p
        if x > 1.0:
            x = 1.0 + p.softening_rate * (x - 1.0)
        return q_peak * _sargin(x, a, d)

    def shear_volumetric_strain(self, eps_a: float, sigma3_eff_kPa: float) -> float:
        """ε_v,shear(ε_a; σ3'), dilation positive (see SandParams)."""
        p = self.params
        if eps_a <= 0.0:
            return 0.0
        s3 = max(sigma3_eff_kPa, 1.0)
        k = self.peak_strain(s3) / p.peak_strain_ref
        e1, w1 = p.dilation_onset_strain * k, p.dilation_onset_width * k
        e2, w2 = p.critical_state_strain * k, p.critical_state_width * k
        d0 = p.contraction_rate
        dm = p.dilation_rate * min(2.0, (s3 / p.p_ref_kPa) ** (-p.dilatancy_stress_exponent))
        return (-d0 * eps_a
                + (d0 + dm) * w1 * (_softplus((eps_a - e1) / w1) - _softplus(-e1 / w1))
                - dm * w2 * (_softplus((eps_a - e2) / w2) - _softplus(-e2 / w2)))

    def _drained_target(self, eps_a_max: float, sigma3_eff_kPa: float) -> float:
        p = self.params
        s3 = max(sigma3_eff_kPa, 0.0)
        elastic = -(s3 - p.reference_effective_stress_kPa) / p.bulk_modulus_kPa
        return self.shear_volumetric_strain(eps_a_max, s3) + elastic

    # -- time step --------------------------------------------------------------------------
    def advance(self, dt_s: float, d_axial_mm: float, *, cell_kPa: float, pore_water_kPa: float,
                pore_air_kPa: float, drainage_open: bool) -> None:
        """Integrate over dt_s seconds during which the platen shortened the specimen by d_axial_mm.

        pore_air_kPa is ignored (saturated). Valve shut: the volume and the water stay put.
        """
        _check_finite(dt_s=dt_s, d_axial_mm=d_axial_mm, cell_kPa=cell_kPa,
                      pore_water_kPa=pore_water_kPa, pore_air_kPa=pore_air_kPa)
        if dt_s < 0:
            raise ValueError(f"DrainedSand.advance: dt_s={dt_s} s is negative; time only runs forward")
        p = self.params
        s3 = max(cell_kPa - pore_water_kPa, 0.0)
        self._move_platen(d_axial_mm)
        target = self._drained_target(self._eps_a_max, s3)
        if drainage_open:
            self._withheld *= math.exp(-dt_s / p.drainage_time_constant_s)
        else:
            self._withheld += target - self._target
        self._target = target
        self._eps_v = target - self._withheld
        self._water_mm3 = self._v0 * self._eps_v
        e_i = p.modulus_number * P_ATM_KPA * (s3 / P_ATM_KPA) ** p.modulus_exponent
        self._q = self._unloaded_deviator(self.drained_deviator(self._eps_a_max, s3),
                                          p.unload_modulus_factor * e_i)
        if s3 > 0.0:
            self._record_peak(self.peak_strain(s3), p.slip_ratio)


# =============================================================================================
# rigid reference specimen (the paper's stainless-steel cylinder)
# =============================================================================================

class RigidSpecimen(_Specimen):
    """A machined steel cylinder: it keeps its shape and volume under any cell pressure.

    Nothing advances: axial strain, volumetric strain, water flow and slip stay 0 whatever the
    pressures, and a platen pushed against it does not shorten it (the load frame's travel is
    taken up by the frame and the cylinder's elastic strain, < 1e-5, is neglected). The deviator
    reads 0: nobody shears the reference cylinder.
    """

    def __init__(self, height_mm: float, diameter_mm: float) -> None:
        super().__init__(height_mm, diameter_mm, void_ratio0=0.0)

    def advance(self, dt_s: float, d_axial_mm: float, *, cell_kPa: float, pore_water_kPa: float,
                pore_air_kPa: float, drainage_open: bool) -> None:
        _check_finite(dt_s=dt_s, d_axial_mm=d_axial_mm, cell_kPa=cell_kPa,
                      pore_water_kPa=pore_water_kPa, pore_air_kPa=pore_air_kPa)
        if dt_s < 0:
            raise ValueError(f"RigidSpecimen.advance: dt_s={dt_s} s is negative; time only runs forward")


# =============================================================================================
# (b) unsaturated soil under axis translation
# =============================================================================================

@dataclass(frozen=True)
class UnsaturatedParams:
    """Silt / clayey sand, compacted, tested under axis translation. kPa, s, fractions.

    Water retention (van Genuchten):  S_r(s) = S_res + (1 − S_res)·[1 + (α s)ⁿ]^(−m), m = 1 − 1/n
    unless given. Suction equalisation: ds/dt = (s_applied − s)/τ_s with s_applied = max(u_a − u_w, 0),
    only while the water drainage is open.
    Compressibility (Barcelona-Basic-Model flavoured): λ(s) = λ0·[(1 − r)·e^(−β s) + r].
    Equilibrium void ratio at net stress p = max(σ3 − u_a, 0):
        e_eq = e0 − κ·ln((p + p_atm)/(p_0 + p_atm))                  elastic
                  − Δe_p                                              plastic (irreversible)
                  − κ_s·ln((s + p_atm)/(s_0 + p_atm))                suction shrinkage
                  + (1 + e0)·ε_v,shear(ε_a,max)                      shear contraction
        Δe_p = max over the history of max(λ(s) − κ, 0)·ln(max(p, p_y)/p_y)
    (virgin compression past the as-compacted yield stress p_y; a ratchet, so unloading or drying
    never undo it, while wetting at p > p_y raises λ(s) and so collapses the soil). The void
    ratio lags: de/dt = (e_eq − e)/τ_c, only while the drainage is open.
    Shear (Bishop, χ = S_r): σ3* = p + S_r·s; q_f = σ3*·2 sin φ/(1 − sin φ);
    E_i = K·p_atm·(σ3*/p_atm)^n_E; q = min(ε/(1/E_i + R_f ε/q_f), q_f) (Duncan–Chang);
    the "peak" is the strain at which q reaches q_f: ε_f = q_f/(E_i(1 − R_f)).
    ε_v,shear(ε) = −c_max·(λ(s)/λ0)·(1 − e^(−ε/ε_c)) (contractive).
    """
    void_ratio0: float = 0.65
    initial_suction_kPa: float = 0.0            # s_0, soil suction at the start
    initial_net_stress_kPa: float = 0.0         # p_0, net stress at which H0, D0 apply
    vg_alpha_per_kPa: float = 0.015              # air entry of a few tens of kPa
    vg_n: float = 1.7
    vg_m: float | None = None                    # None → Mualem's m = 1 − 1/n
    residual_saturation: float = 0.10
    suction_time_constant_s: float = 3.0 * 3600.0
    consolidation_time_constant_s: float = 45.0 * 60.0
    kappa: float = 0.010                          # elastic swelling index (ln scale)
    lambda0: float = 0.10                         # saturated compression index (ln scale)
    lambda_r: float = 0.75                        # λ(∞)/λ(0)
    lambda_beta_per_kPa: float = 0.0125
    yield_net_stress_kPa: float = 30.0           # as-compacted apparent preconsolidation
    kappa_s: float = 0.006                        # suction shrinkage index (ln scale)
    friction_angle_deg: float = 32.0
    modulus_number: float = 200.0
    modulus_exponent: float = 0.5
    failure_ratio: float = 0.9                    # Duncan–Chang R_f
    unload_modulus_factor: float = 3.0
    shear_contraction_max: float = 0.03           # c_max, |ε_v| at large strain, saturated
    shear_contraction_strain: float = 0.05        # ε_c
    slip_ratio: float = 0.3

    @property
    def m(self) -> float:
        return 1.0 - 1.0 / self.vg_n if self.vg_m is None else self.vg_m


class UnsaturatedSoil(_Specimen):
    """Model (b): unsaturated soil, suction-controlled by axis translation (see UnsaturatedParams).

    State: the soil's own matric suction s and void ratio e. Water in the specimen
    V_w = S_r(s)·e·V_s, so the water that has flowed in is V_s·(S_r e − S_r0 e0): it changes when
    S_r changes (equalisation) and when pores compress at S_r < 1, so it differs from the total
    volume change V_s·(e − e0). With the drainage shut both s and e are frozen (nothing flows;
    shearing is at constant volume, the withheld change follows on reopening).
    Integration: s exactly (exponential); e by an exponential integrator with the target at each
    sub-step's midpoint, sub-steps ≤ min(τ_s, τ_c)/200, so any dt from 0.01 s to 600 s is fine.
    """

    def __init__(self, height_mm: float = 100.0, diameter_mm: float = 50.0,
                 params: UnsaturatedParams = UnsaturatedParams()) -> None:
        super().__init__(height_mm, diameter_mm, params.void_ratio0)
        self.params = params
        self._s = max(params.initial_suction_kPa, 0.0)
        self._e = params.void_ratio0
        self._sr0 = self.water_retention(self._s)
        # plastic compression already in the as-mounted specimen is part of e0, not a change
        self._plastic_e0 = self.plastic_compression(params.initial_net_stress_kPa, self._s)
        self._plastic_e = self._plastic_e0
        self._max_substep_s = min(params.suction_time_constant_s, params.consolidation_time_constant_s) / 200.0

    # -- curves -----------------------------------------------------------------------------
    def water_retention(self, suction_kPa: float) -> float:
        """S_r(s), van Genuchten."""
        p = self.params
        return van_genuchten_sr(suction_kPa, p.vg_alpha_per_kPa, p.vg_n, p.m, p.residual_saturation)

    def compression_index(self, suction_kPa: float) -> float:
        """λ(s) = λ0·[(1 − r)·exp(−β s) + r]."""
        p = self.params
        return p.lambda0 * ((1.0 - p.lambda_r) * math.exp(-p.lambda_beta_per_kPa * max(suction_kPa, 0.0)) + p.lambda_r)

    def plastic_compression(self, net_stress_kPa: float, suction_kPa: float) -> float:
        """Candidate Δe_p = max(λ(s) − κ, 0)·ln(max(p, p_y)/p_y) at this (p, s), before the ratchet."""
        p = self.params
        lam = self.compression_index(suction_kPa)
        return max(lam - p.kappa, 0.0) * math.log(max(net_stress_kPa, p.yield_net_stress_kPa) / p.yield_net_stress_kPa)

    def equilibrium_void_ratio(self, net_stress_kPa: float, suction_kPa: float, eps_a_max: float) -> float:
        """e_eq(p, s, ε_a,max) given the plastic compression so far (see UnsaturatedParams)."""
        p = self.params
        pn = max(net_stress_kPa, 0.0)
        s = max(suction_kPa, 0.0)
        plastic = max(self._plastic_e, self.plastic_compression(pn, s))
        e = (p.void_ratio0
             - p.kappa * math.log((pn + P_ATM_KPA) / (max(p.initial_net_stress_kPa, 0.0) + P_ATM_KPA))
             - (plastic - self._plastic_e0)
             - p.kappa_s * math.log((s + P_ATM_KPA) / (max(p.initial_suction_kPa, 0.0) + P_ATM_KPA)))
        if eps_a_max > 0.0:
            lam_ratio = self.compression_index(s) / p.lambda0
            contraction = p.shear_contraction_max * lam_ratio * (1.0 - math.exp(-eps_a_max / p.shear_contraction_strain))
            e -= (1.0 + p.void_ratio0) * contraction
        return e

    def _shear_curve(self, net_stress_kPa: float) -> tuple[float, float, float]:
        """(q_f, E_i, ε_f) for the current suction and saturation."""
        p = self.params
        s3 = max(net_stress_kPa, 0.0) + self.degree_of_saturation * self._s
        sphi = math.sin(math.radians(p.friction_angle_deg))
        q_f = s3 * 2.0 * sphi / (1.0 - sphi)
        e_i = p.modulus_number * P_ATM_KPA * (s3 / P_ATM_KPA) ** p.modulus_exponent
        eps_f = q_f / (e_i * (1.0 - p.failure_ratio)) if e_i > 0.0 else math.inf
        return q_f, e_i, eps_f

    def drained_deviator(self, eps_a: float, net_stress_kPa: float) -> float:
        """q(ε_a) on first loading at the current suction, kPa (Duncan–Chang, capped at q_f)."""
        q_f, e_i, _ = self._shear_curve(net_stress_kPa)
        if eps_a <= 0.0 or q_f <= 0.0:
            return 0.0
        return min(e_i * q_f * eps_a / (q_f + self.params.failure_ratio * e_i * eps_a), q_f)

    # -- state ------------------------------------------------------------------------------
    @property
    def suction_kPa(self) -> float:
        """The soil's matric suction s (lags the applied u_a − u_w by hours), kPa."""
        return self._s

    @property
    def degree_of_saturation(self) -> float:
        return self.water_retention(self._s)

    @property
    def void_ratio(self) -> float:
        return self._e

    # -- time step --------------------------------------------------------------------------
    def advance(self, dt_s: float, d_axial_mm: float, *, cell_kPa: float, pore_water_kPa: float,
                pore_air_kPa: float, drainage_open: bool) -> None:
        """Integrate over dt_s seconds during which the platen shortened the specimen by d_axial_mm."""
        _check_finite(dt_s=dt_s, d_axial_mm=d_axial_mm, cell_kPa=cell_kPa,
                      pore_water_kPa=pore_water_kPa, pore_air_kPa=pore_air_kPa)
        if dt_s < 0:
            raise ValueError(f"UnsaturatedSoil.advance: dt_s={dt_s} s is negative; time only runs forward")
        p = self.params
        net = max(cell_kPa - pore_air_kPa, 0.0)
        s_app = max(pore_air_kPa - pore_water_kPa, 0.0)
        eps_a_start = self._eps_a_max
        self._move_platen(d_axial_mm)
        eps_a_end = self._eps_a_max
        if drainage_open and dt_s > 0.0:
            n_sub = max(1, math.ceil(dt_s / self._max_substep_s))
            h = dt_s / n_sub
            decay_s_half = math.exp(-0.5 * h / p.suction_time_constant_s)
            decay_e = math.exp(-h / p.consolidation_time_constant_s)
            for i in range(n_sub):
                s_mid = s_app + (self._s - s_app) * decay_s_half
                eps_mid = eps_a_start + (eps_a_end - eps_a_start) * (i + 0.5) / n_sub
                self._plastic_e = max(self._plastic_e, self.plastic_compression(net, s_mid))
                e_tgt = self.equilibrium_void_ratio(net, s_mid, eps_mid)
                self._e = e_tgt + (self._e - e_tgt) * decay_e
                self._s = s_app + (s_mid - s_app) * decay_s_half
        else:  # the specimen is sealed: s and e are frozen, but loading beyond yield is remembered
            self._plastic_e = max(self._plastic_e, self.plastic_compression(net, self._s))
        vs = self.solids_volume_mm3
        self._eps_v = (self._e - p.void_ratio0) / (1.0 + p.void_ratio0)
        self._water_mm3 = vs * (self.water_retention(self._s) * self._e - self._sr0 * p.void_ratio0)
        q_f, e_i, eps_f = self._shear_curve(net)
        self._q = self._unloaded_deviator(self.drained_deviator(self._eps_a_max, net),
                                          p.unload_modulus_factor * e_i)
        if q_f > 0.0:
            self._record_peak(eps_f, p.slip_ratio)
