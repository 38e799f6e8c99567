"""The Bouc-Wen element (core/bouc_wen.py): exact n = 1 steps, bound, split invariance, ODE.

The model is integrated in the input voltage (notes/numerics.md): dh/dV = A − B·sgn(dV)·h·|h|^(n−1)
− C·|h|^n. References here are closed-form solutions of that ODE or scipy's solve_ivp on it.
"""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from piezo_flapper_ros.core import bouc_wen as bw
from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams, h_step, slope_dh_dv

P12 = BoucWenParams()  # Table 12
# An n = 2 set with a loop of the same size as Table 12's: B + C = A/h_bound^2 with
# h_bound ~ 7.8 um (B, C in 1/(V·m) for n = 2).
P_N2 = BoucWenParams(B=3000.0, C=300.0, n=2.0)
V_MIN, V_MAX = -20.0, 150.0  # Section 3.6: LA75C output range
# Major loops over the whole range, then minor loops inside, then an asymmetric loop.
PATH = [0.0, 150.0, 0.0, 150.0, 100.0, 40.0, 120.0, 60.0, 80.0, 70.0, -20.0, 150.0, 70.0,
        75.0]

voltages = st.floats(min_value=V_MIN, max_value=V_MAX, allow_nan=False)
paths = st.lists(voltages, min_size=2, max_size=40)
all_sets = st.sampled_from(sorted(bw.NAMED_SETS))


def _ivp_path(p, path, h0=0.0):
    """h after each leg of a piecewise-monotone voltage path, by RK45 at rtol 1e-10."""
    h = h0
    out = []
    for a, b in zip(path[:-1], path[1:]):
        s = 1.0 if b > a else -1.0
        sol = solve_ivp(lambda _v, y: [slope_dh_dv(p, y[0], s)], (a, b), [h],
                        method='RK45', rtol=1e-10, atol=1e-12 * p.h_bound)
        h = float(sol.y[0, -1])
        out.append(h)
    return np.array(out)


def _our_path(p, path, h0=0.0):
    el = BoucWen(p, v0=path[0], h0=h0)
    out = []
    for v in path[1:]:
        el.step(v)
        out.append(el.h)
    return np.array(out)


# --- exact n = 1 steps ---------------------------------------------------------------

def test_virgin_ascent_is_the_closed_form_exponential():
    # From h = 0 rising: dh/dV = A − (B + C)·h, so h = A/(B+C)·(1 − e^(−(B+C)·V)).
    k = P12.B + P12.C
    for v in (1e-6, 0.5, 3.0, 40.0, 150.0):
        exact = P12.A / k * -math.expm1(-k * v)
        assert h_step(P12, 0.0, v) == pytest.approx(exact, rel=1e-13)


def test_reversal_from_the_bound_crosses_zero_where_the_closed_form_says():
    # Falling from h = +A/(B+C): dh/du = −A − (B − C)·h while h > 0, zero at
    # u0 = ln(1 + h0·(B − C)/A)/(B − C); below zero the rate is B + C.
    hb = P12.h_bound
    kd = P12.B - P12.C
    u0 = math.log1p(hb * kd / P12.A) / kd
    assert abs(h_step(P12, hb, -u0)) < 1e-12 * hb
    assert h_step(P12, hb, -0.999 * u0) > 0.0 > h_step(P12, hb, -1.001 * u0)
    # Past zero the step continues on the other exponential from h = 0.
    extra = 7.0
    below = -P12.A / (P12.B + P12.C) * -math.expm1(-(P12.B + P12.C) * extra)
    assert h_step(P12, hb, -(u0 + extra)) == pytest.approx(below, rel=1e-12)


def _bits(x):
    return np.float64(x).tobytes()


# States and moves around the places the n = 1 step branches: zero, signed zeros, tiny
# and huge moves, states past the bound, nan and inf.
_EDGE = [0.0, -0.0, 5e-324, -5e-324, 1e-300, -1e-300, math.inf, -math.inf, math.nan]
edge_states = st.one_of(st.floats(-2 * P12.h_bound, 2 * P12.h_bound),
                        st.sampled_from(_EDGE + [P12.h_bound, -P12.h_bound]))
edge_moves = st.one_of(st.floats(-200.0, 200.0), st.floats(-1e-9, 1e-9),
                       st.sampled_from(_EDGE + [1e300, -1e300]))


@settings(max_examples=600, deadline=None)
@given(name=st.sampled_from(sorted(bw.NAMED_SETS) + ['mounted']), h0=edge_states,
       dv=edge_moves)
def test_unrolled_step_is_the_loop_to_the_bit(name, h0, dv):
    # h_step's n = 1 path is _h_step_loop (the zero-crossing loop) unrolled with its
    # coefficients made once per set; every campaign figure depends on those bits
    # (benchmarks/core_bits.py checks whole runs). 'mounted': the plant's stack.
    if name == 'mounted':
        p = BoucWenParams(A=P12.A * 1.6, B=P12.B * 0.44, C=P12.C)
    else:
        p = bw.NAMED_SETS[name]
    assert _bits(h_step(p, h0, dv)) == _bits(bw._h_step_loop(p, h0, dv))


def test_degenerate_sets_take_the_loop():
    # B = |C| makes one decay rate zero: the unrolled path is not used, and the loop
    # raises where it divides by it, as before.
    flat = BoucWenParams(B=0.03, C=-0.03)
    assert flat._exact_n1 is None
    with pytest.raises(ZeroDivisionError):
        h_step(flat, 1e-6, 1.0)
    assert P_N2._exact_n1 is None
    assert h_step(P_N2, 1e-6, 1.0) == bw._h_step_general(P_N2, 1e-6, 1.0)


def test_zero_step_and_rate_independence():
    assert h_step(P12, 3e-6, 0.0) == 3e-6
    # The element has no time: the same voltages give the same outputs however spaced.
    a = BoucWen().simulate([0.0, 50.0, 20.0, 90.0])
    b = BoucWen().simulate([0.0, 0.0, 50.0, 50.0, 20.0, 90.0])
    assert a[-1] == b[-1]


def test_smallest_forward_slope_is_just_after_reversal_from_saturation():
    # numerics.md: min dy/dV = d − 2AB/(B+C), reached right after reversing from h_bound.
    # The element has no voltage limits: 1000 V legs saturate h to e^(−26) of the bound.
    el = BoucWen()
    el.simulate([0.0, 1000.0, -1000.0])
    assert el.h == pytest.approx(-P12.h_bound, rel=1e-9)
    v0, y0 = el.v, el.y
    dv = 1e-6
    slope = (el.step(v0 + dv) - y0) / dv
    assert slope == pytest.approx(P12.min_slope, rel=1e-4)
    # Anywhere else the slope upward is d − A − (B − C)·|h| > min_slope (h < 0).
    el.simulate([-1000.0, 60.0, 30.0])
    assert el.h < 0.0
    v0, y0, h0 = el.v, el.y, el.h
    slope = (el.step(v0 + dv) - y0) / dv
    assert slope == pytest.approx(P12.d - P12.A - (P12.B - P12.C) * abs(h0), rel=1e-4)
    assert slope > P12.min_slope
    assert P12.min_slope == pytest.approx(P12.d - 2 * P12.A * P12.B / (P12.B + P12.C))


# --- bound ------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(name=all_sets, path=paths)
def test_state_stays_inside_the_bound_from_inside(name, path):
    # numerics.md: |h| <= A/(B+C) for n = 1 when it starts inside (Table 12: 7.66 um).
    p = bw.NAMED_SETS[name]
    el = BoucWen(p, v0=path[0])
    for v in path[1:]:
        el.step(v)
        assert abs(el.h) <= p.h_bound * (1.0 + 1e-12)


@settings(max_examples=200, deadline=None)
@given(frac=st.floats(min_value=-1.0, max_value=1.0), dv=st.floats(-500.0, 500.0))
def test_any_single_step_from_inside_stays_inside(frac, dv):
    h0 = frac * P12.h_bound
    assert abs(h_step(P12, h0, dv)) <= P12.h_bound * (1.0 + 1e-12)


def test_table12_bound_value():
    # numerics.md: Table 12 gives 7.66 um.
    assert P12.h_bound == pytest.approx(7.66e-6, abs=0.01e-6)


# --- split invariance -------------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(path=paths, data=st.data())
def test_any_subdivision_of_the_path_gives_the_same_state(path, data):
    direct = _our_path(P12, path)[-1]
    fine = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        cuts = data.draw(st.lists(st.floats(0.0, 1.0), max_size=12))
        fine += [a + c * (b - a) for c in sorted(cuts)] + [b]
    split = _our_path(P12, fine)[-1]
    assert abs(split - direct) <= 1e-12 * P12.h_bound


def test_uniform_subdivision_down_to_the_plant_sub_step():
    # The plant steps the model every 10 us; a 1 Hz 0-150 V sine moves at most ~5 mV per
    # sub-step. 1e5 steps of one cycle must land where 4 quarter-cycle steps do.
    t = np.linspace(0.0, 1.0, 100001)
    v = 75.0 - 75.0 * np.cos(2.0 * math.pi * t)
    fine = BoucWen()
    fine.simulate(v)
    coarse = BoucWen()
    coarse.simulate([0.0, 150.0, 0.0])
    assert abs(fine.h - coarse.h) <= 1e-11 * P12.h_bound


# --- against solve_ivp ------------------------------------------------------------------

def test_n1_matches_rk45_over_major_and_minor_loops():
    ours = _our_path(P12, PATH)
    ref = _ivp_path(P12, PATH)
    # numerics.md measured agreement to 6.5e-7 (in um); allow 1e-9 of the bound.
    assert np.max(np.abs(ours - ref)) <= 1e-9 * P12.h_bound


@pytest.mark.parametrize('name', ['table15_0.1Hz_sine', 'table15_1Hz_triangle',
                                  'table15_0.05Hz_sine'])
def test_n1_matches_rk45_for_table15_sets(name):
    p = bw.NAMED_SETS[name]
    ours = _our_path(p, PATH)
    ref = _ivp_path(p, PATH)
    assert np.max(np.abs(ours - ref)) <= 1e-9 * p.h_bound


@pytest.mark.parametrize('p', [P_N2, BoucWenParams(B=3000.0, C=-300.0, n=2.0)])
def test_general_n_matches_rk45(p):
    ours = _our_path(p, PATH)
    ref = _ivp_path(p, PATH)
    # The n != 1 path is RK4 with 100 sub-steps per relaxation scale: ~1e-9 relative.
    assert np.max(np.abs(ours - ref)) <= 1e-8 * p.h_bound
    assert np.all(np.abs(ours) <= p.h_bound * (1.0 + 1e-9))


def test_general_n_split_invariance_to_its_truncation_error():
    direct = _our_path(P_N2, PATH)[-1]
    fine = np.concatenate([np.linspace(a, b, 30)[:-1] for a, b in zip(PATH[:-1], PATH[1:])]
                          + [[PATH[-1]]])
    assert abs(_our_path(P_N2, list(fine))[-1] - direct) <= 1e-8 * P_N2.h_bound


# --- parameter problems -------------------------------------------------------------------

@pytest.mark.parametrize('changes, reason', [
    ({'C': 0.024332686}, 'B must exceed |C|'),        # B == C
    ({'C': -0.03}, 'B must exceed |C|'),               # |C| > B
    ({'A': 0.0}, 'A must be > 0'),
    ({'A': -1e-7}, 'A must be > 0'),
    ({'d': 0.0}, 'd must be > 0'),
    ({'n': 0.5}, 'n must be >= 1'),
    ({'A': math.nan}, 'A must be finite'),
    ({'B': math.inf}, 'B must be finite'),
    ({'C': -math.inf}, 'C must be finite'),
    ({'d': math.nan}, 'd must be finite'),
])
def test_bad_parameters_are_rejected_with_the_reason(changes, reason):
    from dataclasses import replace
    p = replace(P12, **changes)
    assert any(reason in r for r in p.problems())
    with pytest.raises(ValueError, match=reason.replace('|', r'\|')):
        BoucWen(p)
    el = BoucWen()
    with pytest.raises(ValueError, match=reason.replace('|', r'\|')):
        el.set_params(p)
    assert el.params == P12


def test_table_parameters_are_accepted():
    for name, p in bw.NAMED_SETS.items():
        assert p.problems() == [], name


def test_live_parameter_change_keeps_the_state():
    el = BoucWen()
    el.simulate([0.0, 120.0, 60.0])
    h = el.h
    el.set_params(bw.NAMED_SETS['table15_1Hz_triangle'])
    assert el.h == h and el.v == 60.0
