"""The PI controller (core/pi.py) and the loop's mode switch (core/loop.py).

Invariants: bumpless live change of ki, anti-windup that bounds the integral and
recovers, output inside [u_min, u_max], refusal of non-finite inputs and bad settings,
bumpless open_loop -> pi switch of LoopController.
"""

import math

from hypothesis import given, settings, strategies as st
import pytest

from piezo_flapper_ros.core.loop import (JOIN_FOLLOW_V, LoopController, MAX_DT_STEPS,
                                         StampedLoop)
from piezo_flapper_ros.core.pi import ANTIWINDUP, PIController, PIGains
from piezo_flapper_ros.core.plant import Plant, PlantParams

DT = 1e-4  # the 10 kHz control rate (docs/model.md)


# --- bumpless gain change ---------------------------------------------------------------

@pytest.mark.parametrize('antiwindup', ANTIWINDUP)
def test_live_ki_change_does_not_jump_the_output(antiwindup):
    e = 2e-6  # constant error, 2 um; kp·e = 0.2 V, ki·e = 1e4 V/s: no saturation
    ki1, ki2 = 5e9, 1.5e10
    c = PIController(PIGains(ki=ki1, antiwindup=antiwindup))
    u = [c.step(e, DT) for _ in range(100)]
    c.update_gains(ki=ki2)
    u += [c.step(e, DT) for _ in range(100)]
    jumps = [b - a for a, b in zip(u[:-1], u[1:])]
    # Each step adds dt·ki·e to the integral, before and after the change alike; a
    # controller that stored ∫e·dt would jump by (ki2 − ki1)·∫e = 1 V here.
    assert max(abs(j) for j in jumps) <= DT * ki2 * e * (1 + 1e-9)
    # The first output after the change still carries the last old-ki increment; from
    # then on the slope is the new one: the change alters the slope, never the value.
    assert jumps[99] == pytest.approx(DT * ki1 * e, rel=1e-9)
    assert jumps[100] == pytest.approx(DT * ki2 * e, rel=1e-9)


def test_live_ki_change_with_feedforward_is_bumpless_too():
    c = PIController()
    u0 = [c.step(1e-6, DT, feedforward=30.0) for _ in range(50)][-1]
    c.update_gains(ki=2e10)
    u1 = c.step(1e-6, DT, feedforward=30.0)
    assert abs(u1 - u0) <= DT * 5e9 * 1e-6 * (1 + 1e-9)


# --- anti-windup -------------------------------------------------------------------------

E_WINDUP = 1e-3  # 1 mm error: kp·e = 100 V, plus 500 V of integral per step


def _windup_run(antiwindup, dt=DT, e=E_WINDUP):
    """Push into u_max for 0.1 s, then a small opposite error; return (max|I|, steps)."""
    c = PIController(PIGains(antiwindup=antiwindup))
    peak = 0.0
    for k in range(int(0.1 / dt)):
        u = c.step(e, dt)
        if k > 0:
            assert u == c.gains.u_max   # saturated and staying there, no chatter
        peak = max(peak, abs(c.integral))
    for k in range(int(2.0 / dt)):
        if c.step(-1e-6, dt) < c.gains.u_max:
            return peak, k + 1
    return peak, math.inf


def test_antiwindup_bounds_the_integral_and_recovers_faster_than_none():
    g = PIGains()
    e = E_WINDUP
    peak_none, rec_none = _windup_run('none')
    # Without anti-windup the integral grows as ki·e·t: 5e9·1e-3·0.1 = 5e5 V...
    assert peak_none == pytest.approx(g.ki * e * 0.1, rel=0.01)
    # ...and takes I/(ki·1 um) = 0.1 s to unwind: 1000 steps.
    assert rec_none >= 900
    # Back-calculation holds the integral at its tracking level, independent of how long
    # the output is saturated: I* = u_max − kp·e + dt·ki·e/(1 − e^(−dt/Tt)) = 553 V.
    i_star = g.u_max - g.kp * e + DT * g.ki * e / -math.expm1(-DT / g.tt)
    peak_bc, rec_bc = _windup_run('back_calculation')
    assert peak_bc <= i_star * (1 + 1e-9)
    # Conditional integration freezes the integral at the one step before saturating.
    peak_ci, rec_ci = _windup_run('conditional_integration')
    assert peak_ci == pytest.approx(DT * g.ki * e, rel=1e-12)
    for rec in (rec_bc, rec_ci):
        # Leaves the limit at least 10 times sooner than without anti-windup.
        assert rec * 10 <= rec_none
    # Back-calculation's tracking leaves the limit within a few steps.
    assert rec_bc <= 5


def test_conditional_integration_freezes_at_the_integral_it_had():
    # A moderate error that saturates only once the integral has grown: conditional
    # integration stops adding while the error pushes into the limit, so the integral
    # stays at its value when the limit was hit (plus one step).
    c = PIController(PIGains(antiwindup='conditional_integration'))
    e = 1e-4  # kp·e = 10 V; the integral adds dt·ki·e = 50 V per step
    held = []
    for _ in range(100):
        c.step(e, DT)
        held.append(c.integral)
    assert c.saturated
    assert max(held) <= 150.0 + DT * 5e9 * e
    assert held[-1] == held[10]


@settings(max_examples=100, deadline=None)
@given(dt=st.floats(1e-6, 1e-2), kp=st.floats(1e3, 1e7), ki=st.floats(1e6, 1e11),
       tt=st.sampled_from([0.0, 1e-6, 1e-4, 1e-2]))
def test_back_calculation_is_stable_for_any_step_ratio(dt, kp, ki, tt):
    # dt/Tt from ~1e-4 to ~1e6. With the output held at u_max, the exact tracking step
    # I' = I + dt·ki·e + f·(u_max − kp·e − I), f = 1 − e^(−dt/Tt), contracts to
    # I* = u_max − kp·e + dt·ki·e/f monotonically; forward Euler (f = dt/Tt) rings and
    # diverges once dt > 2·Tt (the defaults at 10 kHz have dt/Tt = 5).
    g = PIGains(kp=kp, ki=ki, tracking_time_constant=tt)
    c = PIController(g)
    e = 1e-3 + 200.0 / kp         # kp·e >= 201 V: saturated from the first step
    f = -math.expm1(-dt / g.tt)
    i_star = g.u_max - kp * e + dt * ki * e / f
    dist = abs(c.integral - i_star)
    for _ in range(200):
        assert c.step(e, dt) == g.u_max
        new = abs(c.integral - i_star)
        assert new <= dist * (1.0 + 1e-9) + 1e-9 * abs(i_star)
        dist = new


# --- output range, inputs, settings -----------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(errors=st.lists(st.floats(-1e-2, 1e-2), min_size=1, max_size=60),
       ff=st.floats(-500.0, 500.0), dt=st.floats(1e-6, 1e-1),
       antiwindup=st.sampled_from(ANTIWINDUP),
       limits=st.tuples(st.floats(-200.0, 200.0), st.floats(0.1, 300.0)))
def test_output_never_leaves_the_limits(errors, ff, dt, antiwindup, limits):
    lo, width = limits
    c = PIController(PIGains(u_min=lo, u_max=lo + width, antiwindup=antiwindup))
    for e in errors:
        u = c.step(e, dt, feedforward=ff)
        assert lo <= u <= lo + width


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_error_or_feedforward_is_refused(bad):
    c = PIController()
    c.step(1e-6, DT)
    i, u = c.integral, c.u
    with pytest.raises(ValueError, match='non-finite'):
        c.step(bad, DT)
    with pytest.raises(ValueError, match='non-finite'):
        c.step(1e-6, DT, feedforward=bad)
    assert (c.integral, c.u) == (i, u)


def test_non_positive_or_non_finite_dt_holds_the_output():
    c = PIController()
    u = c.step(1e-6, DT)
    i = c.integral
    for dt in (0.0, -DT, math.nan, math.inf):
        assert c.step(5e-6, dt) == u
    assert c.integral == i


@pytest.mark.parametrize('kwargs, reason', [
    ({'u_min': 10.0, 'u_max': 5.0}, 'output limits must be ordered'),
    ({'u_min': 5.0, 'u_max': 5.0}, 'output limits must be ordered'),
    ({'u_max': math.nan}, 'u_max must be finite'),
    ({'kp': -1.0}, 'kp and ki must be >= 0'),
    ({'ki': math.inf}, 'ki must be finite'),
    ({'antiwindup': 'clamp'}, 'antiwindup must be one of'),
    ({'tracking_time_constant': -1e-3}, 'tracking_time_constant must be >= 0'),
    ({'ki': 0.0}, 'back_calculation needs tracking_time_constant > 0'),
])
def test_inconsistent_settings_are_refused_with_a_reason(kwargs, reason):
    g = PIGains(**kwargs)
    assert any(reason in r for r in g.problems())
    with pytest.raises(ValueError, match=reason):
        PIController(g)
    c = PIController()
    with pytest.raises(ValueError, match=reason):
        c.set_gains(g)
    assert c.gains == PIGains()


def test_p_only_with_explicit_tracking_time_is_accepted():
    assert PIGains(ki=0.0, tracking_time_constant=1e-3).problems() == []
    assert PIGains(ki=0.0, antiwindup='none').problems() == []


# --- bumpless mode switch ---------------------------------------------------------------

@pytest.mark.parametrize('target', ['pi', 'pi_feedforward'])
def test_open_loop_to_pi_switch_is_bumpless(target):
    plant = Plant(PlantParams(strain_gauge_noise_m=0.0, laser_noise_m=0.0))
    ctrl = LoopController(mode='open_loop')
    out = plant.output
    for _ in range(300):  # 30 ms at 30 V: the 1645 Hz mode has settled
        u = ctrl.step(DT, ref_voltage=30.0)
        out = plant.step(u, DT)
    ctrl.set_mode(target)
    ref = out.strain_gauge + 1e-6  # 1 um away from where the plant sits
    ff = 31.0                      # any feedforward: the integral absorbs it
    drives = []
    for _ in range(50):
        u = ctrl.step(DT, ref_displacement=ref, feedforward=ff, feedback=out.strain_gauge)
        drives.append(u)
        out = plant.step(u, DT)
    assert drives[0] == pytest.approx(30.0, abs=1e-12)
    g = ctrl.pi.gains
    # Afterwards the drive moves by kp·Δe + dt·ki·e per step, e <= 1 um: no jump.
    steps = [abs(b - a) for a, b in zip([30.0] + drives[:-1], drives)]
    assert max(steps) <= g.kp * 1e-6 + DT * g.ki * 1e-6 + 1e-9


@pytest.mark.parametrize('ramp_s', [0.0, 0.2])
def test_join_far_from_the_reference_ramps_back_without_a_step(ramp_s):
    # A controller restarted after the real-time watchdog drove the stack to 0 V, with
    # the sine's reference at 10 um (test_realtime.py's restart), at the 500 Hz gains.
    from piezo_flapper_ros.core.compensator import InverseBoucWen
    from piezo_flapper_ros.schema.pi_controller import REALTIME_GAINS
    dt = 1.0 / 500.0
    g = REALTIME_GAINS[500.0]
    plant = Plant(PlantParams(strain_gauge_noise_m=0.0, laser_noise_m=0.0))
    ctrl = LoopController(PIGains(kp=g['kp'], ki=g['ki']), 'pi_feedforward')
    p = plant.params
    comp = InverseBoucWen(p.bouc_wen, p.stroke_gain, ctrl.pi.gains.u_min, ctrl.pi.gains.u_max)
    ref = 10e-6
    out = plant.output
    ctrl.start_from(out.v_piezo, out.strain_gauge, ramp_s)
    drives, err = [out.v_piezo], []
    for _ in range(250):
        u = ctrl.step(dt, ref_displacement=ref, feedforward=comp.step(ref),
                      feedback=out.strain_gauge)
        drives.append(u)
        out = plant.step(u, dt)
        err.append(abs(ref - out.strain_gauge))
    steps = [abs(b - a) for a, b in zip(drives, drives[1:])]
    assert steps[0] == pytest.approx(0.0, abs=1e-12)    # the join itself: no bump
    if ramp_s == 0.0:
        # The PI's full step response: the integral takes ki*e*dt = 10 V in one step.
        assert max(steps) > 5.0
    else:
        # Along the ramp the reference moves 10 um / 100 steps: kp*0.1 um + ki*e*dt per
        # step, e at most a few tenths of a um. Below the loop's own largest step while
        # it tracked the 1 Hz sine in the real-time test (2.6 V measured).
        assert max(steps) < 1.0
    # Back on the reference within the ramp + 0.1 s, either way.
    assert max(err[int((ramp_s + 0.1) / dt):]) < 0.05e-6


# --- StampedLoop: the controller node's per-sample rules ----------------------------------

PERIOD_NS = 2_000_000      # 500 Hz


def _stamped(join='never', ramp_s=0.0, kp=0.0, ki=1e9):
    gains = PIGains(kp=kp, ki=ki, antiwindup='conditional_integration')
    return StampedLoop(LoopController(gains, 'pi'), PERIOD_NS * 1e-9, join,
                       ramp_s)


def test_stamped_loop_takes_dt_from_the_stamps_at_most_max_dt_steps_periods():
    s = _stamped()
    e = 1e-7            # ki*e*period = 0.2 V per period of constant error
    per_period = 1e9 * e * PERIOD_NS * 1e-9
    u = [s.step(k * PERIOD_NS, 0.0, ref_displacement=e) for k in range(3)]
    # Output before the integral's update: 0, one period, two periods.
    assert u == pytest.approx([0.0, per_period, 2 * per_period], abs=1e-12)
    # Samples 3 and 4 skipped: the step at 5 integrates the three periods since 2 (the
    # next output shows it).
    u.append(s.step(5 * PERIOD_NS, 0.0, ref_displacement=e))
    u.append(s.step(6 * PERIOD_NS, 0.0, ref_displacement=e))
    assert u[-1] - u[-2] == pytest.approx(3 * per_period, abs=1e-12)
    # A gap of 50 periods (a stall): at most MAX_DT_STEPS of them integrated.
    u.append(s.step(56 * PERIOD_NS, 0.0, ref_displacement=e))
    u.append(s.step(57 * PERIOD_NS, 0.0, ref_displacement=e))
    assert u[-1] - u[-2] == pytest.approx(MAX_DT_STEPS * per_period, abs=1e-12)


@pytest.mark.parametrize('join,held,first', [('never', 5.0, 0.5), ('always', 0.0, 0.0),
                                             ('always', 5.0, 5.0), ('held', 5.0, 5.0),
                                             ('held', 1e-4, 0.5)])
def test_stamped_loop_joins_the_held_voltage_by_its_rule(join, held, first):
    # kp*e = 0.5 V: a fresh start outputs that; a join outputs what the stack holds.
    s = _stamped(join, kp=5e5)
    assert s.step(0, 0.0, held, ref_displacement=1e-6) == pytest.approx(first, abs=1e-12)
    assert s.v_joined == held
    assert not s.needs_stack_voltage


def test_stamped_loop_joins_again_while_the_stack_does_not_follow():
    s = _stamped('always', ramp_s=0.2, kp=5e5, ki=5e8)
    assert s.step(0, 0.0, 0.0, ref_displacement=10e-6) == 0.0
    assert s.needs_stack_voltage       # along the ramp
    # The plant holds its safe 0 V for 20 samples: each time it is more than JOIN_FOLLOW_V
    # off the last drive the controller joins it again, so the drive never runs away: at
    # most JOIN_FOLLOW_V plus one ramp step (below 1 V, the join test above).
    drives = [s.step(k * PERIOD_NS, 0.0, 0.0, ref_displacement=10e-6) for k in range(1, 21)]
    assert s.rejoins > 0 and max(drives) < 2 * JOIN_FOLLOW_V
    # Once the stack follows its drives there is no further re-join.
    n = s.rejoins
    v = drives[-1]
    for k in range(21, 60):
        v = s.step(k * PERIOD_NS, 0.0, v, ref_displacement=10e-6)
    assert s.rejoins == n


def test_stamped_loop_counts_a_refused_step_as_taken():
    s = _stamped()
    with pytest.raises(ValueError, match='feedback missing'):
        s.step(0, math.nan, ref_displacement=1e-6)
    assert s.last_ns == 0
    with pytest.raises(ValueError, match='join must be one of'):
        _stamped('sometimes')


def test_mode_switch_refuses_unknown_modes_and_missing_inputs():
    ctrl = LoopController(mode='pi')
    with pytest.raises(ValueError, match='mode must be one of'):
        ctrl.set_mode('manual')
    with pytest.raises(ValueError, match='feedback missing'):
        ctrl.step(DT, ref_displacement=1e-6)
    with pytest.raises(ValueError, match='mode must be one of'):
        LoopController(mode='closed')
