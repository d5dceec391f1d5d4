"""Behaviour of the simulated soils that stand behind the simulated triaxial world.

The numbers are the method's: a 71 × 137 mm dense sand sheared drained at 1 mm/min under 100 kPa
(contraction to about 2 %, dilation to about +3 % at 11 %), and a silt under axis translation
whose suction equalises over hours.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from tests.fakes.soil import DrainedSand, SandParams, UnsaturatedParams, UnsaturatedSoil

HOUR = 3600.0
RATE_MM_PER_S = 1.0 / 60.0   # 1 mm/min


def _drained(soil, dt_s, d_axial_mm=0.0, cell=100.0, water=0.0, air=0.0, open_=True):
    soil.advance(dt_s, d_axial_mm, cell_kPa=cell, pore_water_kPa=water, pore_air_kPa=air,
                 drainage_open=open_)


def _shear_sand(soil, seconds, dt_s=1.0, cell=100.0, open_=True):
    """Shear at 1 mm/min for `seconds`, recording (ε_a, ε_v, water, q, peak, slip) per step."""
    rows = []
    for _ in range(round(seconds / dt_s)):
        _drained(soil, dt_s, RATE_MM_PER_S * dt_s, cell=cell, open_=open_)
        rows.append((soil.axial_strain, soil.volumetric_strain, soil.water_volume_change_mm3,
                     soil.deviator_kPa, soil.peak_axial_strain, soil.post_peak_slip_mm))
    return rows


@pytest.fixture(scope="module")
def sand_test():
    """The paper's drained test: 16 mm at 1 mm/min in 1 s steps, cell 100 kPa, back 0."""
    sand = DrainedSand()
    rows = _shear_sand(sand, 16 * 60)
    ea, ev, water, q = (np.array([r[i] for r in rows]) for i in range(4))
    return sand, rows, ea, ev, water, q


def _vg(s, alpha, n, sres):
    """van Genuchten with Mualem's m = 1 − 1/n, written out here independently of the fake."""
    return sres + (1 - sres) * (1 + (alpha * s) ** n) ** (-(1 - 1 / n))


# --- (a) drained sand --------------------------------------------------------------------------

def test_initial_geometry_is_the_nominal_cylinder():
    sand = DrainedSand()
    assert sand.volume0_mm3 == pytest.approx(math.pi / 4 * 71.0 ** 2 * 137.0, rel=1e-12)
    assert (sand.height0_mm, sand.diameter0_mm) == (137.0, 71.0)
    assert sand.volume_mm3 == sand.volume0_mm3
    assert sand.axial_strain == sand.volumetric_strain == sand.water_volume_change_mm3 == 0.0
    assert sand.peak_axial_strain is None and sand.post_peak_slip_mm == 0.0
    assert sand.suction_kPa == 0.0 and sand.degree_of_saturation == 1.0
    assert sand.void_ratio == pytest.approx(SandParams().void_ratio0)


def test_drained_sand_contracts_to_about_2_percent_then_dilates(sand_test):
    sand, _, ea, ev, _, _ = sand_test
    i_min = int(np.argmin(ev))
    assert -0.0045 <= ev[i_min] <= -0.0015
    assert 0.01 <= ea[i_min] <= 0.03
    assert np.all(np.diff(ev[:i_min]) <= 0) and np.all(np.diff(ev[i_min:]) >= 0)
    assert 0.025 <= np.interp(0.11, ea, ev) <= 0.035
    assert sand.volume_mm3 == pytest.approx(sand.volume0_mm3 * (1 + ev[-1]), rel=1e-12)
    assert sand.void_ratio > SandParams().void_ratio0  # dense sand ends looser than it started


def test_drained_water_flow_is_exactly_the_volume_change(sand_test):
    sand, _, _, ev, water, _ = sand_test
    np.testing.assert_allclose(water, sand.volume0_mm3 * ev, rtol=1e-9, atol=0)
    assert water.min() < 0 < water[-1]  # expelled while contracting, drawn in while dilating


def test_deviator_peaks_near_3_to_4_percent_then_softens(sand_test):
    sand, rows, ea, _, _, q = sand_test
    i_peak = int(np.argmax(q))
    assert 0.03 <= ea[i_peak] <= 0.04
    assert 300 <= q[i_peak] <= 450          # φ' ≈ 40° at σ3' = 100 kPa
    assert q[-1] < 0.85 * q[i_peak]          # softening towards the residual
    assert np.all(np.diff(q[:i_peak]) > 0) and np.all(np.diff(q[i_peak + 1:]) < 0)
    assert sand.peak_axial_strain == pytest.approx(ea[i_peak], abs=2 * RATE_MM_PER_S / 137.0)
    peaks = [r[4] for r in rows]
    assert all(p is None for p in peaks[:i_peak])


def test_post_peak_slip_grows_only_after_the_peak(sand_test):
    sand, rows, ea, _, _, _ = sand_test
    before = [r[5] for r in rows if r[4] is None]
    after = [(r[0], r[5]) for r in rows if r[4] is not None]
    assert before and after and all(s == 0.0 for s in before)
    (e1, s1), (e2, s2) = after[len(after) // 3], after[-1]
    slip_per_mm = (s2 - s1) / ((e2 - e1) * sand.height0_mm)
    assert 0.4 <= slip_per_mm <= 0.6
    assert all(b[1] >= a[1] for a, b in zip(after, after[1:]))


def test_peak_strain_and_strength_grow_with_effective_confinement():
    def peak(cell, back):
        sand = DrainedSand()
        rows = _shear_sand(sand, 12 * 60, dt_s=2.0, cell=cell)
        q = [r[3] for r in rows]
        return sand.peak_axial_strain, max(q)

    e50, q50 = peak(50.0, 0.0)
    e100, q100 = peak(100.0, 0.0)
    e400, q400 = peak(400.0, 0.0)
    assert e50 < e100 < e400 and q50 < q100 < q400
    assert q400 / q100 == pytest.approx(4.0, rel=0.05)  # Mohr–Coulomb: q_peak ∝ σ3'


def test_effective_confinement_is_cell_minus_pore_water():
    a, b = DrainedSand(), DrainedSand()
    for _ in range(300):
        _drained(a, 1.0, RATE_MM_PER_S, cell=100.0, water=0.0)
        _drained(b, 1.0, RATE_MM_PER_S, cell=500.0, water=400.0)
    assert b.deviator_kPa == pytest.approx(a.deviator_kPa, rel=1e-12)
    assert b.volumetric_strain == pytest.approx(a.volumetric_strain, rel=1e-12)


def test_shut_drainage_freezes_volume_and_water_while_shortening():
    sand = DrainedSand()
    _shear_sand(sand, 3 * 60)
    v, w, q = sand.volume_mm3, sand.water_volume_change_mm3, sand.deviator_kPa
    _shear_sand(sand, 60, open_=False)          # 1 mm with the valve shut
    assert sand.axial_strain == pytest.approx(4.0 / 137.0, rel=1e-9)
    assert sand.volume_mm3 == v
    assert sand.water_volume_change_mm3 == w
    assert sand.deviator_kPa != q               # the frame still loads the specimen

    # reopened, the withheld volume change follows, and the specimen rejoins the drained curve
    reference = DrainedSand()
    _shear_sand(reference, 4 * 60)
    _drained(sand, 120.0, open_=True)
    assert sand.volumetric_strain == pytest.approx(reference.volumetric_strain, rel=1e-6)
    assert sand.water_volume_change_mm3 == pytest.approx(sand.volume0_mm3 * sand.volumetric_strain, rel=1e-9)


def test_isotropic_effective_stress_change_is_a_small_drained_elastic_volume_change():
    sand = DrainedSand()
    _drained(sand, 10.0, cell=100.0)
    assert sand.volumetric_strain == 0.0        # V0 is the volume at the reference σ3' = 100 kPa
    _drained(sand, 10.0, cell=200.0, open_=False)
    assert sand.volumetric_strain == 0.0        # shut: no water can leave
    _drained(sand, 120.0, cell=200.0, open_=True)
    assert sand.volumetric_strain == pytest.approx(-100.0 / 50_000.0, rel=1e-6)  # K = 50 MPa
    assert sand.water_volume_change_mm3 == pytest.approx(sand.volume0_mm3 * sand.volumetric_strain, rel=1e-9)


def _sand_history(dt_s):
    sand = DrainedSand()
    out = []
    plan = [  # (seconds, mm/s, cell, valve open)
        (600.0, RATE_MM_PER_S, 100.0, True),
        (240.0, 0.0, 100.0, False),           # hold, valve shut, photos
        (120.0, RATE_MM_PER_S, 100.0, False),  # a careless 2 mm with the valve shut
        (300.0, 0.0, 100.0, True),
        (300.0, RATE_MM_PER_S, 150.0, True),
        (120.0, -RATE_MM_PER_S, 150.0, True),  # unload 2 mm
        (180.0, RATE_MM_PER_S, 150.0, True),
    ]
    for seconds, rate, cell, open_ in plan:
        for _ in range(round(seconds / dt_s)):
            _drained(sand, dt_s, rate * dt_s, cell=cell, open_=open_)
        out.append([sand.axial_strain, sand.volumetric_strain, sand.water_volume_change_mm3,
                    sand.deviator_kPa, sand.peak_axial_strain or 0.0, sand.post_peak_slip_mm])
    return np.array(out)


def _unsat_history(dt_s):
    soil = UnsaturatedSoil()
    out = []
    plan = [  # (seconds, mm/s, cell, u_w, u_a, valve open)
        (2 * HOUR, 0.0, 110.0, 0.0, 100.0, True),      # suction 0 → 100 kPa
        (600.0, 0.0, 110.0, 0.0, 100.0, False),
        (1 * HOUR, 0.0, 200.0, 0.0, 100.0, True),      # consolidate at 100 kPa net stress
        (1 * HOUR, 0.002, 200.0, 0.0, 100.0, True),    # shear 7.2 mm
    ]
    for seconds, rate, cell, uw, ua, open_ in plan:
        for _ in range(round(seconds / dt_s)):
            soil.advance(dt_s, rate * dt_s, cell_kPa=cell, pore_water_kPa=uw, pore_air_kPa=ua,
                         drainage_open=open_)
        out.append([soil.axial_strain, soil.volumetric_strain, soil.water_volume_change_mm3,
                    soil.deviator_kPa, soil.suction_kPa, soil.degree_of_saturation])
    return np.array(out)


@pytest.mark.parametrize("history", [_sand_history, _unsat_history], ids=["sand", "unsaturated"])
def test_results_do_not_depend_on_the_step_size(history):
    fine, coarse = history(1.0), history(60.0)
    assert np.all(np.isfinite(fine))
    scale = np.maximum(np.abs(fine).max(axis=0), 1e-12)   # per quantity, so zero crossings are fair
    assert np.all(np.abs(coarse - fine) <= 1e-3 * scale), (fine, coarse)
    assert np.all(np.abs(coarse - fine) <= 1e-3 * np.abs(fine) + 1e-9 * scale)


@pytest.mark.parametrize("make", [DrainedSand, UnsaturatedSoil], ids=["sand", "unsaturated"])
def test_fifty_hertz_calls_match_one_long_call(make):
    many, one = make(), make()
    for _ in range(3000):   # 60 s at 50 Hz
        many.advance(0.02, 0.02 * RATE_MM_PER_S, cell_kPa=150.0, pore_water_kPa=0.0,
                     pore_air_kPa=50.0, drainage_open=True)
    one.advance(60.0, 1.0, cell_kPa=150.0, pore_water_kPa=0.0, pore_air_kPa=50.0, drainage_open=True)
    for name in ("axial_strain", "volumetric_strain", "water_volume_change_mm3", "deviator_kPa"):
        assert getattr(many, name) == pytest.approx(getattr(one, name), rel=1e-3, abs=1e-9), name


@pytest.mark.parametrize("make", [DrainedSand, UnsaturatedSoil], ids=["sand", "unsaturated"])
def test_zero_pressures_and_zero_steps_give_finite_state(make):
    soil = make()
    names = ("axial_strain", "volumetric_strain", "volume_mm3", "water_volume_change_mm3",
             "deviator_kPa", "suction_kPa", "degree_of_saturation", "void_ratio", "post_peak_slip_mm")
    for dt, d_ax in [(0.0, 0.0), (0.0, 0.5), (1.0, 0.0), (600.0, 3.0), (0.01, -0.2), (0.0, 0.0)]:
        soil.advance(dt, d_ax, cell_kPa=0.0, pore_water_kPa=0.0, pore_air_kPa=0.0, drainage_open=True)
        soil.advance(dt, d_ax, cell_kPa=0.0, pore_water_kPa=20.0, pore_air_kPa=0.0, drainage_open=False)
        assert all(math.isfinite(getattr(soil, n)) for n in names)
    assert soil.deviator_kPa == 0.0             # no confinement, no strength (cohesionless)
    with pytest.raises(ValueError, match="negative"):
        soil.advance(-1.0, 0.0, cell_kPa=0.0, pore_water_kPa=0.0, pore_air_kPa=0.0, drainage_open=True)
    with pytest.raises(ValueError, match="cell_kPa"):
        soil.advance(1.0, 0.0, cell_kPa=float("nan"), pore_water_kPa=0.0, pore_air_kPa=0.0, drainage_open=True)


# --- (b) unsaturated soil under axis translation ------------------------------------------------

def _hold(soil, seconds, *, cell, uw, ua, open_=True, dt_s=600.0, d_axial_per_s=0.0):
    for _ in range(round(seconds / dt_s)):
        soil.advance(dt_s, d_axial_per_s * dt_s, cell_kPa=cell, pore_water_kPa=uw, pore_air_kPa=ua,
                     drainage_open=open_)


def test_suction_equalisation_takes_hours_with_a_first_order_approach():
    p = UnsaturatedParams()
    tau = p.suction_time_constant_s
    assert 1 * HOUR <= tau <= 10 * HOUR
    soil = UnsaturatedSoil(params=p)
    water = []
    for _ in range(round(20 * tau / 600.0)):
        _hold(soil, 600.0, cell=110.0, uw=0.0, ua=100.0)
        water.append(soil.water_volume_change_mm3)
    water = np.array(water)
    w_eq = water[-1]
    assert w_eq < 0                                          # drying expels water
    assert abs(water[-2] - w_eq) < 1e-6 * abs(w_eq)          # equilibrium reached
    frac = water / w_eq
    assert np.all(np.diff(frac) > 0) and frac[-1] == pytest.approx(1.0)
    i_tau = round(tau / 600.0) - 1
    assert 0.55 <= frac[i_tau] <= 0.75
    assert frac[round(HOUR / 600.0) - 1] < 0.4              # far from equilibrium after an hour
    assert soil.suction_kPa == pytest.approx(100.0, rel=1e-6)


def test_suction_does_not_equalise_with_drainage_shut():
    soil = UnsaturatedSoil()
    _hold(soil, 10 * HOUR, cell=110.0, uw=0.0, ua=100.0, open_=False)
    assert soil.water_volume_change_mm3 == 0.0
    assert soil.suction_kPa == UnsaturatedParams().initial_suction_kPa
    assert soil.volumetric_strain == 0.0


def test_total_volume_change_differs_from_water_volume_change():
    soil = UnsaturatedSoil()
    _hold(soil, 15 * HOUR, cell=110.0, uw=0.0, ua=100.0)
    d_total = soil.volume_mm3 - soil.volume0_mm3
    d_water = soil.water_volume_change_mm3
    assert d_total < 0 and d_water < 0                       # shrinks a little, drains a lot
    assert abs(d_total - d_water) > 0.5 * abs(d_water)


@pytest.mark.parametrize("suction", [20.0, 100.0, 300.0])
def test_degree_of_saturation_follows_van_genuchten_at_equilibrium(suction):
    p = UnsaturatedParams()
    soil = UnsaturatedSoil(params=p)
    _hold(soil, 25 * p.suction_time_constant_s, cell=150.0, uw=100.0, ua=100.0 + suction)
    sr = _vg(suction, p.vg_alpha_per_kPa, p.vg_n, p.residual_saturation)
    assert soil.suction_kPa == pytest.approx(suction, rel=1e-6)
    assert soil.degree_of_saturation == pytest.approx(sr, abs=1e-6)
    # water in the specimen = S_r · (voids); it started saturated with e0
    vs = soil.volume0_mm3 / (1 + p.void_ratio0)
    e = soil.volume_mm3 / vs - 1
    assert soil.void_ratio == pytest.approx(e, rel=1e-9)
    assert soil.water_volume_change_mm3 == pytest.approx(vs * (sr * e - p.void_ratio0), rel=1e-6)


def test_consolidation_under_higher_net_stress_reduces_volume_with_a_lag():
    p = UnsaturatedParams()
    soil = UnsaturatedSoil(params=p)
    _hold(soil, 10 * HOUR, cell=110.0, uw=100.0, ua=100.0)    # s = 0, net 10 kPa, settled
    v_start, w_start = soil.volume_mm3, soil.water_volume_change_mm3
    _hold(soil, 1.0, cell=200.0, uw=100.0, ua=100.0, dt_s=1.0)   # net 100 kPa
    assert soil.volume_mm3 == pytest.approx(v_start, rel=1e-3)   # no instantaneous collapse
    tau_c = p.consolidation_time_constant_s
    assert 10 * 60 <= tau_c <= 2 * HOUR
    _hold(soil, tau_c - 1.0, cell=200.0, uw=100.0, ua=100.0, dt_s=tau_c - 1.0)
    v_tau = soil.volume_mm3
    _hold(soil, 20 * tau_c, cell=200.0, uw=100.0, ua=100.0)
    v_end = soil.volume_mm3
    assert v_end < v_tau < v_start
    assert 0.5 <= (v_start - v_tau) / (v_start - v_end) <= 0.75
    # saturated: every mm³ of pore space lost is a mm³ of water expelled
    assert soil.water_volume_change_mm3 - w_start == pytest.approx(v_end - v_start, rel=1e-9)


def test_suction_stiffens_the_soil_and_partial_saturation_expels_less_water():
    def consolidate(suction):
        soil = UnsaturatedSoil()
        _hold(soil, 20 * HOUR, cell=110.0, uw=100.0 - suction, ua=100.0)
        v0, w0 = soil.volume_mm3, soil.water_volume_change_mm3
        _hold(soil, 10 * HOUR, cell=250.0, uw=100.0 - suction, ua=100.0)
        return v0 - soil.volume_mm3, w0 - soil.water_volume_change_mm3, soil

    dv_sat, dw_sat, _ = consolidate(0.0)
    dv_dry, dw_dry, dry = consolidate(100.0)
    assert 0 < dv_dry < dv_sat
    assert 0 < dw_dry < dv_dry                        # the air-filled part of the voids drains no water
    assert dw_dry == pytest.approx(dry.degree_of_saturation * dv_dry, rel=0.02)


def test_wetting_under_load_collapses_and_drying_does_not_undo_compression():
    soil = UnsaturatedSoil()
    _hold(soil, 20 * HOUR, cell=110.0, uw=0.0, ua=100.0)          # s = 100
    _hold(soil, 10 * HOUR, cell=300.0, uw=0.0, ua=100.0)          # net 200 kPa
    v_loaded = soil.volume_mm3
    _hold(soil, 30 * HOUR, cell=300.0, uw=100.0, ua=100.0)        # wet to s = 0
    v_wet = soil.volume_mm3
    assert v_wet < v_loaded                                       # collapse on wetting
    _hold(soil, 30 * HOUR, cell=300.0, uw=0.0, ua=100.0)          # dry back to s = 100
    assert soil.volume_mm3 <= v_wet * (1 + 1e-9)


def test_slow_drained_shearing_at_constant_suction():
    soil = UnsaturatedSoil()
    _hold(soil, 40 * HOUR, cell=200.0, uw=0.0, ua=100.0)          # s = 100, net 100, settled
    v0, w0, s0 = soil.volume_mm3, soil.water_volume_change_mm3, soil.suction_kPa
    q, ev = [], []
    rate = 0.02 / 60.0                                             # 0.02 mm/min: 20 mm in ~17 h
    for _ in range(round(20.0 / rate / 600.0)):
        _hold(soil, 600.0, cell=200.0, uw=0.0, ua=100.0, d_axial_per_s=rate)
        q.append(soil.deviator_kPa)
        ev.append(soil.volumetric_strain)
    q = np.array(q)
    assert np.all(np.diff(q) >= 0) and q[0] > 0                   # hyperbolic hardening to a plateau
    assert np.all(np.diff(np.diff(q)) <= 1e-9)                    # concave: stiffness decays
    assert soil.volume_mm3 < v0                                    # contractive
    assert soil.water_volume_change_mm3 < w0                       # compressing pores expel water
    assert soil.suction_kPa == pytest.approx(s0, abs=0.01)
    # Bishop-type strength: suction adds S_r·s to the net confining stress
    phi = math.radians(UnsaturatedParams().friction_angle_deg)
    q_f = (100.0 + soil.degree_of_saturation * 100.0) * 2 * math.sin(phi) / (1 - math.sin(phi))
    assert q[-1] == pytest.approx(q_f, rel=1e-6)
    assert soil.peak_axial_strain is not None and soil.post_peak_slip_mm > 0
