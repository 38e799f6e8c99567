"""Speed of the Plant against scipy's solve_ivp on the same model, at matched accuracy.

    python benchmarks/bench_plant.py [--duration 1.0] [--frequency 10.0]

Both simulate the open-loop actuator for `duration` seconds of a 0-15 um drive (the
nominal voltage for 15 um at the nozzle point, Section 4.3) at `frequency` Hz, with the
drive held over each 10 kHz control step (what a closed loop gives the plant):

- Plant: the package's simulator at its default internal rate (100 kHz, 10 sub-steps per
  control step): exact first-order amplifier step, exact n = 1 Bouc-Wen step in the
  voltage, exact ZOH step of the 1645 Hz mode.
- solve_ivp: the same equations as one ODE with states (v, h, x, x'): the amplifier as
  dv/dt = clip(2π·f_bw·(u − v), ±slew), the Bouc-Wen as dh/dt = dh/dV·dv/dt and the mode
  as x'' = ω²·(coupling·(d·v − h) − x) − 2ζω·x'. The held drive jumps at every control
  step, so the integration restarts there (as a closed-loop co-simulation must).

The truth is DOP853 at rtol 1e-12. The Plant's error against it (max |Δx| at the APA tip)
is the accuracy to match: the table lists RK45 at several rtol and the speed ratio at the
loosest rtol that is at least as accurate as the Plant. Figures are from one run.
"""

import argparse
import math
import os
import sys
import time

# One BLAS thread: idle BLAS threads spinning after a call would be billed as CPU time.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from piezo_flapper_ros.core import thesis  # noqa: E402
from piezo_flapper_ros.core.bouc_wen import slope_dh_dv  # noqa: E402
from piezo_flapper_ros.core.plant import Plant, PlantParams  # noqa: E402
from piezo_flapper_ros.core.signals import Sine  # noqa: E402

CONTROL_RATE_HZ = 10e3
RTOLS = (1e-4, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 1e-8)


def drive(params, duration, frequency):
    """Return the held drive per control step (V): 0 V to the 15 um voltage, sine."""
    v_15um = thesis.CLOSED_LOOP_STROKE_M / (params.stroke_gain * params.bouc_wen.d)
    ref = Sine(amplitude=v_15um / 2.0, offset=v_15um / 2.0, frequency_hz=frequency,
               cycles=max(1, int(round(duration * frequency))), unit='V')
    n = int(round(duration * CONTROL_RATE_HZ))
    return ref.value(np.arange(n) / CONTROL_RATE_HZ)


def run_plant(params, u):
    """Return (x_apa after every control step, wall seconds, CPU seconds)."""
    plant = Plant(params)
    dt = 1.0 / CONTROL_RATE_HZ
    x = np.empty(u.size)
    w0, c0 = time.perf_counter(), time.process_time()
    for k, uk in enumerate(u):
        x[k] = plant.step(float(uk), dt).x_apa
    return x, time.perf_counter() - w0, time.process_time() - c0


def _rhs(params):
    p = params
    bw = p.bouc_wen
    w_bw = 2.0 * math.pi * p.amp_bandwidth_hz
    wn = 2.0 * math.pi * p.mode_hz
    two_zeta_wn = 2.0 * p.damping_ratio * wn
    slew = p.slew_v_per_s

    def f(_t, y, target):
        v, h, x, xd = y
        dv = min(max(w_bw * (target - v), -slew), slew)
        dh = slope_dh_dv(bw, h, dv) * dv if dv != 0.0 else 0.0
        u = p.coupling * (bw.d * v - h)
        return (dv, dh, xd, wn * wn * (u - x) - two_zeta_wn * xd)

    return f


def run_ivp(params, u, method, rtol):
    """Return (x at the end of every control step, wall s, CPU s) from solve_ivp."""
    f = _rhs(params)
    dt = 1.0 / CONTROL_RATE_HZ
    # Absolute tolerances on each state's own scale: 150 V, 10 um, 10 um, 0.1 m/s.
    atol = rtol * np.array([150.0, 1e-5, 1e-5, 0.1])
    y = np.zeros(4)
    x = np.empty(u.size)
    w0, c0 = time.perf_counter(), time.process_time()
    for k, uk in enumerate(u):
        target = min(max(float(uk), params.v_min), params.v_max)
        sol = solve_ivp(f, (k * dt, (k + 1) * dt), y, method=method, rtol=rtol, atol=atol,
                        args=(target,))
        y = sol.y[:, -1]
        x[k] = y[2]
    return x, time.perf_counter() - w0, time.process_time() - c0


def main(argv=None):
    """Run the comparison and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=1.0, help='simulated seconds')
    ap.add_argument('--frequency', type=float, default=10.0, help='drive frequency, Hz')
    args = ap.parse_args(argv)
    params = PlantParams()
    u = drive(params, args.duration, args.frequency)
    sim = args.duration

    x_true, t_true, _ = run_ivp(params, u, 'DOP853', 1e-12)
    x_plant, w_plant, c_plant = run_plant(params, u)
    err_plant = float(np.max(np.abs(x_plant - x_true)))
    rows = [('Plant (100 kHz internal)', '-', err_plant, w_plant, c_plant)]
    matched = None
    looser = None
    for rtol in RTOLS:
        x, wall, cpu = run_ivp(params, u, 'RK45', rtol)
        err = float(np.max(np.abs(x - x_true)))
        rows.append(('solve_ivp RK45', f'{rtol:.0e}', err, wall, cpu))
        if matched is None and err <= err_plant:
            matched = rows[-1]
        elif matched is None:
            looser = rows[-1]

    print(f'{sim:g} s of a 0-15 um, {args.frequency:g} Hz drive held at '
          f'{CONTROL_RATE_HZ / 1e3:g} kHz; truth: DOP853 rtol 1e-12 ({t_true:.1f} s wall)')
    print(f'{"method":<26}{"rtol":>7}{"max |dx| nm":>13}{"wall s":>9}{"CPU s":>8}'
          f'{"sim s/wall s":>14}')
    for name, rtol, err, wall, cpu in rows:
        print(f'{name:<26}{rtol:>7}{1e9 * err:>13.3g}{wall:>9.3f}{cpu:>8.3f}'
              f'{sim / wall:>14.3g}')
    if matched is None:
        print('no RK45 rtol tried was as accurate as the Plant')
        return 1
    for label, row in (('matched accuracy', matched), ('next looser rtol', looser)):
        if row is None:
            continue
        _, rtol, err, wall, cpu = row
        print(f'{label}: RK45 rtol {rtol} ({1e9 * err:.3g} nm vs Plant {1e9 * err_plant:.3g} '
              f'nm): Plant/solve_ivp speed ratio {wall / w_plant:.1f} (wall), '
              f'{cpu / c_plant:.1f} (CPU); {sim / w_plant:.3g} vs {sim / wall:.3g} '
              'simulated s per wall s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
