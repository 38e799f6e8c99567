"""Bit-identity check of the core simulations, for changes that must not move one bit.

    python benchmarks/core_bits.py --save before.npz     # on the old code
    python benchmarks/core_bits.py --compare before.npz  # on the new code: exit 1 if any differs

Runs representative core simulations and keeps every array: open loop, feedforward, PI,
PI + compensator (Table 16), charge drive (Table 17), step, chirp, the Plant driven
directly, the bare Bouc-Wen element, and the core run (core.loop.simulate) of every
scenario in config/scenarios under each of its profiles, made from the scenario's node
parameters as the nodes make their core objects. Scenario runs are cut to --steps
control steps (the campaign's figures come from the same per-step code); --full also
runs Table 16's 0.05 Hz points whole (1e6 steps each). Arrays are compared with
np.array_equal (NaN equal to NaN) and byte for byte.
"""

import argparse
from dataclasses import replace
import os
import sys
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
sys.path.insert(0, ROOT)

from piezo_flapper_ros.core import loop, signals, thesis  # noqa: E402
from piezo_flapper_ros.core.bouc_wen import BoucWen, NAMED_SETS  # noqa: E402
from piezo_flapper_ros.core.pi import PIGains  # noqa: E402
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model  # noqa: E402

RATE = 10000.0
THESIS_PI = PIGains(kp=1.0e6, ki=5.0e9)
UM = 1e-6
FIELDS = ('t', 'reference', 'feedforward', 'drive', 'v_piezo', 'strain_gauge', 'laser',
          'x_flapper')


def _record(out, name, rec):
    for f in FIELDS:
        out[f'{name}/{f}'] = getattr(rec, f)
    if rec.estimate is not None:
        out[f'{name}/estimate'] = rec.estimate


def _sine(freq, cycles=5, unit='m'):
    if unit == 'm':
        return signals.Sine(amplitude=7.5 * UM, offset=7.5 * UM, frequency_hz=freq,
                            cycles=cycles)
    return signals.Sine(amplitude=22.7, offset=22.7, frequency_hz=freq, cycles=cycles,
                        unit='V')


def core_runs(out, full):
    """Make the runs test_thesis_core.py and the core tests make, some shortened."""
    sim = loop.simulate
    for mode in ('pi', 'pi_feedforward'):
        for freq in (1.0, 10.0):
            _record(out, f'table16_{freq}_{mode}_thesis', sim(_sine(freq), RATE, mode,
                                                              gains=THESIS_PI))
            _record(out, f'table16_{freq}_{mode}_default', sim(_sine(freq), RATE, mode))
        dur = None if full else 3.0
        _record(out, f'table16_0.05_{mode}_thesis',
                sim(_sine(0.05), RATE, mode, gains=THESIS_PI, duration=dur))
    _record(out, 'open_loop_bare_0.05', sim(signals.Sine(amplitude=75.0, offset=75.0,
                                                         frequency_hz=0.05, cycles=2,
                                                         unit='V'),
                                            thesis.LASER_RATE_HZ, 'open_loop',
                                            PlantParams(flapper_mounted=False),
                                            duration=10.0))
    ramp_v = signals.Ramp(high=50.0, low=0.0, leg_s=10.0, cycles=2, unit='V')
    _record(out, 'fig60_open_loop', sim(ramp_v, RATE, 'open_loop', duration=3.0))
    g = PlantParams().stroke_gain * PlantParams().bouc_wen.d
    ramp_m = signals.Ramp(high=g * 50.0, low=0.0, leg_s=10.0, cycles=2, unit='m')
    _record(out, 'fig60_feedforward', sim(ramp_m, RATE, 'feedforward', duration=3.0))
    for amp in ('voltage', 'charge'):
        for freq in (1.0, 10.0, 100.0):
            p = PlantParams(amplifier_mode=amp)
            _record(out, f'table17_{amp}_{freq}', sim(_sine(freq, unit='V'), RATE,
                                                      'open_loop', p,
                                                      duration=min(5.0 / freq, 2.0)))
        _record(out, f'table17_model_{amp}', sim(_sine(100.0, unit='V'), RATE, 'open_loop',
                                                 thesis_model(PlantParams(amplifier_mode=amp))))
    _record(out, 'noise_free_0.05', sim(_sine(0.05, 2), RATE, 'pi',
                                        thesis_model(PlantParams(strain_gauge_noise_m=0.0)),
                                        duration=3.0))
    step = signals.Step(amplitude=10 * UM, offset=0.0, t_step=0.01, duration=0.05)
    quiet = PlantParams(strain_gauge_noise_m=0.0, laser_noise_m=0.0)
    for rate in (2000.0, 5000.0, RATE):
        _record(out, f'step_{rate}', sim(step, rate, 'pi', quiet))
    _record(out, 'step_model', sim(step, RATE, 'pi', thesis_model(quiet)))
    chirp = signals.Chirp(amplitude=0.5 * UM, offset=0.0, f0_hz=5.0, f1_hz=2000.0,
                          duration=4.0)
    _record(out, 'chirp', sim(chirp, RATE, 'pi', duration=1.0))
    log_chirp = signals.Chirp(amplitude=1.0, offset=20.0, f0_hz=0.1, f1_hz=100.0,
                              duration=2.0, method='logarithmic', unit='V')
    _record(out, 'chirp_log_open', sim(log_chirp, RATE, 'open_loop'))
    tri = signals.Triangle(amplitude=7.5 * UM, offset=7.5 * UM, frequency_hz=5.0, cycles=2)
    _record(out, 'triangle_pi_ff_lead', sim(tri, RATE, 'pi_feedforward', lead_periods=1.0))
    _record(out, 'adaptive', sim(_sine(10.0, 3), RATE, 'pi_feedforward', adaptive=True))
    changes = [(0.05, replace(PlantParams(), bouc_wen=NAMED_SETS['table15_0.1Hz_triangle'])),
               (0.12, PlantParams(amplifier_mode='charge'))]
    _record(out, 'plant_changes', sim(_sine(10.0, 2), RATE, 'pi_feedforward',
                                      plant_changes=changes))
    # The Plant driven directly (test_thesis_core's broadband drive) and the bare element.
    plant = Plant(thesis_model(PlantParams(laser_rate_hz=0.0)))
    drive = 30.0 + np.random.default_rng(1).standard_normal(4000)
    rows = []
    for u in drive:
        o = plant.step(float(u), 1 / 20e3)
        rows.append((o.v_piezo, o.x_apa, o.x_flapper, o.strain_gauge, o.laser))
    out['plant_direct'] = np.array(rows)
    v = 75.0 - 75.0 * np.cos(2 * np.pi * np.arange(8001) / 4000)
    out['bouc_wen_element'] = np.array(BoucWen().simulate(v))
    for name, p in NAMED_SETS.items():
        out[f'bouc_wen_{name}'] = np.array(BoucWen(p).simulate(v[::7]))
    out['bouc_wen_n2'] = np.array(BoucWen(replace(NAMED_SETS['table12'], n=1.5,
                                                  B=0.02 / 6e-6 ** 0.5,
                                                  C=0.002 / 6e-6 ** 0.5)).simulate(v[::40]))


def scenario_runs(out, steps):
    """Make the core run of every scenario under each profile (its node parameters)."""
    from piezo_flapper_ros.runner import experiment, scenario as scn
    from piezo_flapper_ros.schema import bouc_wen_compensator as bwc, pi_controller as pic
    from piezo_flapper_ros.schema import plant_simulator as ps
    d = os.path.join(ROOT, 'config', 'scenarios')
    for name in sorted(os.listdir(d)):
        sc = scn.load(os.path.join(d, name))
        for profile in sc.profiles:
            params, _, ref = experiment.prepare(sc, profile)
            run_sc = scn.for_profile(sc, profile)

            def values(specs, node):
                v = {s.name: s.default for s in specs}
                v.update(params.get(node, {}))
                return v
            pv = values(ps.MODEL_SPECS + ps.RUN_SPECS, 'plant_simulator')
            cv = values(bwc.SPECS, 'bouc_wen_compensator')
            kv = values(pic.SPECS, 'pi_controller')
            rate = float(run_sc.control_rate_hz)
            adaptive = bwc.adaptive_settings(cv) if cv['adaptive'] else None
            rec = loop.simulate(ref, rate, kv['mode'], ps.plant_params_from(pv),
                                pic.gains_from(kv), bwc.compensator_params(cv),
                                duration=min(float(ref.duration), (steps - 1) / rate),
                                adaptive=adaptive, lead_periods=cv['lead_periods'],
                                charge_factor=cv['adaptive_charge_factor'])
            _record(out, f'scenario_{sc.name}_{profile}', rec)


def h_step_moves(out):
    """Keep h_step over random states and moves on every named set and the mounted stack."""
    from piezo_flapper_ros.core.bouc_wen import h_step
    rng = np.random.default_rng(7)
    bound = 2.0 * NAMED_SETS['table12'].h_bound
    h0 = np.concatenate([rng.uniform(-bound, bound, 20000), [0.0, -0.0, 1e-300, -1e-300]])
    dv = np.concatenate([rng.uniform(-150.0, 150.0, 10000), rng.uniform(-1e-6, 1e-6, 10000),
                         [0.0, -0.0, 1e-300, -1e-300]])
    sets = dict(NAMED_SETS, mounted=PlantParams().mounted_bouc_wen)
    pairs = list(zip(h0.tolist(), dv.tolist()))
    for name, p in sets.items():
        out[f'h_step_{name}'] = np.array([h_step(p, a, b) for a, b in pairs])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument('--save', metavar='NPZ')
    g.add_argument('--compare', metavar='NPZ')
    ap.add_argument('--steps', type=int, default=20000,
                    help='control steps per scenario run (default 20000)')
    ap.add_argument('--full', action='store_true',
                    help="also Table 16's 0.05 Hz points whole (1e6 steps each)")
    a = ap.parse_args(argv)
    out = {}
    t0 = time.process_time()
    core_runs(out, a.full)
    h_step_moves(out)
    t1 = time.process_time()
    scenario_runs(out, a.steps)
    t2 = time.process_time()
    print(f'{len(out)} arrays; CPU {t1 - t0:.1f} s core runs, {t2 - t1:.1f} s scenario runs')
    if a.save:
        np.savez(a.save, **out)
        return 0
    ref = np.load(a.compare)
    bad = sorted(set(ref.files) ^ set(out))
    for k in sorted(set(ref.files) & set(out)):
        x, y = ref[k], out[k]
        if not (x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
                and x.tobytes() == y.tobytes()):
            bad.append(k)
    n_runs = len({k.split('/')[0] for k in out})
    print(f'{n_runs} runs, {len(out)} arrays compared: '
          + ('all bit-identical' if not bad else f'{len(bad)} differ: {", ".join(bad)}'))
    return 1 if bad else 0


if __name__ == '__main__':
    sys.exit(main())
