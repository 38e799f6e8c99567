"""The inverse Bouc-Wen feedforward (core/compensator.py).

Compensator ∘ model is the identity: the compensator's voltages fed to a Bouc-Wen element
with the same parameters give back y_ref/stroke_gain. Ill-posed parameters (d at or below
2AB/(B+C), notes/numerics.md) are refused; the output is clamped to the amplifier range.
"""

from dataclasses import replace
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.core import bouc_wen as bw
from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams
from piezo_flapper_ros.core.compensator import InverseBoucWen, ReferencePreview
from piezo_flapper_ros.core.plant import PlantParams

P12 = BoucWenParams()
GAIN = PlantParams().stroke_gain  # coupling × lever, nozzle metres per free-stroke metre
V_MIN, V_MAX = -20.0, 150.0      # Section 3.6
# Free-stroke targets reachable from any state inside the bound: y(V_MIN) <= d·V_MIN + h_b
# = −4.4 um and y(V_MAX) >= d·V_MAX − h_b = 82.7 um (Table 12), so [0, 80] um always is.
Y_FREE_MAX = 80e-6


def _reachable_max(p):
    # The same bound for any set: d·V_MAX − h_b (Table 15's 1 Hz triangle: 79.3 um).
    return min(Y_FREE_MAX, p.d * V_MAX - p.h_bound)


INVERTIBLE = [name for name, p in bw.NAMED_SETS.items() if not p.invertibility_problem()]


def _roundtrip(p, refs, gain):
    comp = InverseBoucWen(p, gain, V_MIN, V_MAX)
    model = BoucWen(p)
    worst = 0.0
    for r in refs:
        v = comp.step(r)
        assert V_MIN <= v <= V_MAX
        y = model.step(v)
        worst = max(worst, abs(y - r / gain))
        # The compensator's own state is the model's: same voltage path, same h.
        assert comp.h == model.h
    return worst


@settings(max_examples=150, deadline=None)
@given(name=st.sampled_from(INVERTIBLE),
       fractions=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=40),
       gain=st.sampled_from([1.0, GAIN]))
def test_compensator_then_model_is_the_identity(name, fractions, gain):
    p = bw.NAMED_SETS[name]
    refs = [gain * f * _reachable_max(p) for f in fractions]
    assert _roundtrip(p, refs, gain) <= 1e-12


def test_identity_on_a_slow_sine_with_minor_loops():
    # A quasi-static path: 2000 points per leg, a major loop then nested minor loops.
    refs = []
    for lo, hi in ((0.0, 80e-6), (10e-6, 60e-6), (30e-6, 40e-6)):
        n = 2000
        refs += [GAIN * (lo + (hi - lo) * 0.5 * (1 - math.cos(math.pi * k / n)))
                 for k in range(n)]
        refs += [GAIN * (hi - (hi - lo) * 0.5 * (1 - math.cos(math.pi * k / n)))
                 for k in range(n)]
    assert _roundtrip(P12, refs, GAIN) <= 1e-12


def test_table12_and_all_table15_sets_that_are_well_posed():
    # With Table 12's d (Table 15 gives none), only these Table 15 sets keep
    # d > 2AB/(B+C); the others are refused below.
    assert set(INVERTIBLE) == {'table12', 'table15_0.1Hz_sine', 'table15_1Hz_triangle'}


@pytest.mark.parametrize('name', sorted(set(bw.NAMED_SETS) - set(INVERTIBLE)))
def test_table15_sets_with_d_below_the_limit_are_refused(name):
    p = bw.NAMED_SETS[name]
    assert p.min_slope <= 0.0
    with pytest.raises(ValueError, match=r'd > 2AB/\(B\+C\)'):
        InverseBoucWen(p)


def test_invertibility_boundary_is_d_equal_2ab_over_b_plus_c():
    limit = 2.0 * P12.A * P12.B / (P12.B + P12.C)  # 0.373 um/V for Table 12 (numerics.md)
    assert limit == pytest.approx(0.373e-6, abs=0.001e-6)
    with pytest.raises(ValueError, match=r'invertibility requires d > 2AB/\(B\+C\)'):
        InverseBoucWen(replace(P12, d=limit))
    with pytest.raises(ValueError, match=r'd > 2AB/\(B\+C\)'):
        InverseBoucWen(replace(P12, d=0.9 * limit))
    InverseBoucWen(replace(P12, d=1.01 * limit))  # just above: accepted
    comp = InverseBoucWen()
    with pytest.raises(ValueError, match=r'd > 2AB/\(B\+C\)'):
        comp.set_params(replace(P12, d=0.5 * limit))
    assert comp.params == P12


def test_broken_parameters_name_the_problem():
    with pytest.raises(ValueError, match=r'B must exceed \|C\|'):
        InverseBoucWen(replace(P12, C=-P12.B))
    with pytest.raises(ValueError, match='stroke_gain'):
        InverseBoucWen(P12, stroke_gain=0.0)
    with pytest.raises(ValueError, match='stroke_gain'):
        InverseBoucWen(P12, stroke_gain=math.nan)
    with pytest.raises(ValueError, match='v_min must be below v_max'):
        InverseBoucWen(P12, 1.0, 150.0, -20.0)


def test_output_is_clamped_to_the_amplifier_range():
    comp = InverseBoucWen(P12, GAIN, V_MIN, V_MAX)
    assert comp.step(GAIN * 1e-3) == V_MAX        # 1 mm: far beyond 82.7 um
    model = BoucWen(P12)
    model.step(V_MAX)
    assert comp.h == model.h                      # state follows the clamped voltage
    assert comp.step(-GAIN * 1e-3) == V_MIN
    model.step(V_MIN)
    assert comp.h == model.h
    # Back inside the range the identity holds again from the clamped state.
    v = comp.step(GAIN * 20e-6)
    assert abs(model.step(v) - 20e-6) <= 1e-12
    # The model output reports what the clamped drive really gives.
    assert comp.model_output() == pytest.approx(GAIN * model.y, rel=1e-12)


def test_non_finite_reference_is_refused_and_state_kept():
    comp = InverseBoucWen(P12, GAIN)
    comp.step(GAIN * 30e-6)
    v, h = comp.v, comp.h
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match='non-finite'):
            comp.step(bad)
    assert (comp.v, comp.h) == (v, h)


def test_preview_is_exact_on_a_quadratic_and_passes_through_at_lead_zero():
    q = [1e-6 + 2e-7 * k - 3e-9 * k * k for k in range(12)]
    for lead in (0.5, 1.0, 2.0):
        pre = ReferencePreview(lead)
        got = [pre.step(y) for y in q]
        k = np.arange(12) + lead
        want = 1e-6 + 2e-7 * k - 3e-9 * k * k
        np.testing.assert_allclose(got[2:], want[2:], rtol=0, atol=1e-18)
    off = ReferencePreview(0.0)
    assert [off.step(y) for y in q] == q


def test_preview_error_on_a_sine_within_its_third_order_bound():
    # The bound in ReferencePreview's docstring: a (2 pi f T)^3 lead(lead+1)(lead+2)/6.
    a, f, T, lead = 7.5e-6, 100.0, 1e-4, 1.0
    t = np.arange(400) * T
    y = a * np.sin(2 * np.pi * f * t)
    pre = ReferencePreview(lead)
    got = np.array([pre.step(v) for v in y])
    want = a * np.sin(2 * np.pi * f * (t + lead * T))
    err = np.abs(got - want)[2:].max()
    bound = a * (2 * np.pi * f * T) ** 3 * lead * (lead + 1) * (lead + 2) / 6
    assert err <= bound and err > 0.1 * bound
    # ...while not predicting is off by the whole period's travel, 0.063 a.
    assert np.abs(y - want)[2:].max() > 50 * bound


@pytest.mark.parametrize('d_new', [0.55e-6, 0.65e-6])
def test_a_live_d_change_is_bumpless_and_takes_effect(d_new):
    # Issue 21: V = (y/g + h)/d stepped by ~3 V at the top of a 15 um sine when d went
    # from Table 12's 0.602 to 0.55 / 0.65 um/V with h kept. rebase() moves h so the new
    # model gives the held voltage for the current displacement (measured: a first step
    # of 0.016-0.023 V against 0.019 V, the largest step of the unchanged run at 1 Hz).
    p = P12
    p2 = replace(p, d=d_new)
    rate, f = 10000.0, 1.0
    t = np.arange(int(3 * rate) + 1) / rate
    y = 7.5e-6 - 7.5e-6 * np.cos(2 * np.pi * f * t)
    k0 = int(1.5 * rate)            # cycle 1's top: the largest voltage, the largest jump
    runs = {}
    for how in ('unchanged', 'set_params', 'rebase'):
        inv = InverseBoucWen(p, GAIN)
        v = []
        for k, yk in enumerate(y):
            if k == k0 and how == 'set_params':
                inv.set_params(p2)
            elif k == k0 and how == 'rebase':
                inv.rebase(p2, GAIN)
            v.append(inv.step(yk))
        runs[how] = np.array(v)
    normal = np.max(np.abs(np.diff(runs['unchanged'])))
    jump_kept_h = abs(runs['set_params'][k0] - runs['set_params'][k0 - 1])
    jump = abs(runs['rebase'][k0] - runs['rebase'][k0 - 1])
    assert jump_kept_h > 100 * normal                  # the bump the issue measured
    # The new model's own increment for this step (its slope differs by d'/d).
    assert jump <= normal * p.d / min(p.d, d_new) * 1.05
    assert np.max(np.abs(np.diff(runs['rebase']))) <= jump_kept_h / 50
    # The offset fades as the state forgets its start: within 0.5 % of the stroke's
    # voltage (~50 V) of the switched model one and a half cycles later.
    late = k0 + int(1.5 * rate) - 1
    assert abs(runs['rebase'][late] - runs['set_params'][late]) < 0.25
    # A, B or C alone: h is kept, as set_params does.
    a = InverseBoucWen(p, GAIN)
    b = InverseBoucWen(p, GAIN)
    for yk in y[:k0]:
        a.step(yk)
        b.step(yk)
    a.set_params(replace(p, A=1.1 * p.A))
    b.rebase(replace(p, A=1.1 * p.A), GAIN)
    assert math.isclose(a.h, b.h, rel_tol=1e-12, abs_tol=1e-18)
