"""tune: PI gains and anti-windup time constant for an identified model, against Table 7.

    ros2 run piezo_flapper_ros tune --model params.yaml --out gains.yaml [options]

Reads the plant_simulator section of a parameter file (identify's output; without
--model the package's thesis model), tunes kp, ki and the back-calculation time constant
at the control rate (core/tuning.py), prints what the gains achieve (Table 7 figures,
gain and phase margins, amplifier use, the limiting constraint) and writes gains.yaml, a
ROS 2 parameter file for /pi_controller (--target: another namespace) to load at start
with --params-file or live with `ros2 param load` or a parameter-set call.
Exit status: 0 the spec is met, 1 it cannot be met at this rate (the best gains are
still written, and the report says which requirement misses and by how much), 2 bad
input.
"""

import argparse
import json
import math
from pathlib import Path
import sys

from .core import thesis
from .core import tuning
from .core.plant import MODEL_TERMS, thesis_model
from .identify import (_json_safe, IdentifyError, node_key, read_parameter_file,
                       write_parameter_file)

EXIT_OK, EXIT_INFEASIBLE, EXIT_BAD_INPUT = 0, 1, 2


def load_model(path):
    """Read PlantParams from a parameter file's plant_simulator section (else defaults).

    The model is what the file holds: assembly terms (issue 18) it does not set are
    neutral (plant.MODEL_TERMS), since an identified model has none beyond its fit.
    Without a file: the thesis's model (plant.thesis_model()).
    """
    from .nodes.plant_simulator import plant_params_from
    if path is None:
        return thesis_model()
    nodes = read_parameter_file(path)
    if 'plant_simulator' not in nodes:
        raise IdentifyError(f'{path}: no plant_simulator section')
    plant = plant_params_from(dict(MODEL_TERMS, **nodes['plant_simulator']))
    bad = plant.problems()
    if bad:
        raise IdentifyError(f'{path}: ' + '; '.join(bad))
    return plant


def gains_data(gains, namespace=''):
    """Return the gains file as a dict: the live-settable PI parameters."""
    return {node_key('pi_controller', namespace): {'ros__parameters': {
        'kp': float(gains.kp), 'ki': float(gains.ki), 'antiwindup': gains.antiwindup,
        'tracking_time_constant': float(gains.tracking_time_constant),
        'u_min': float(gains.u_min), 'u_max': float(gains.u_max)}}}


_UNITS = {'rise_time_s': (1e3, 'ms'), 'settling_time_s': (1e3, 'ms'),
          'overshoot_percent': (1.0, '%'), 'undershoot_percent': (1.0, '%'),
          'bandwidth_hz': (1.0, 'Hz'), 'phase_margin_deg': (1.0, 'deg'),
          'gain_margin_db': (1.0, 'dB'), 'amplifier_slew': (1e-6, 'V/us'),
          'stable': (1.0, '|pole|')}


def _value(name, v):
    scale, unit = _UNITS.get(name, (1.0, ''))
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(f'{q:.4g}' for q in v) + '] V'
    return f'{v * scale:.4g} {unit}' if math.isfinite(v) else 'n/a'


def report_lines(result):
    """Human-readable lines of a TuningResult."""
    g = result.gains
    lines = [f'PI tuned at {result.rate_hz:g} Hz, mode {result.mode}, '
             f'{result.evaluations} candidate gain sets judged:',
             f'  kp = {g.kp:.6g} V/m ({g.kp * 1e-6:.4g} V/um), ki = {g.ki:.6g} V/(m s) '
             f'({g.ki * 1e-6:.4g} V/(um s))',
             f'  anti-windup {g.antiwindup}, tracking time constant '
             f'{g.tracking_time_constant * 1e6:.4g} us; drive limits {g.u_min:g} .. {g.u_max:g} V',
             f'  step {result.test.amplitude * 1e6:g} um at {result.test.t_step * 1e3:g} ms '
             '(nonlinear model, true nozzle position between and at the samples):']
    for name, c in result.evaluation.constraints.items():
        lim = _value(name, c['limit'])
        slack = c['slack']
        margin = f'{100.0 * slack:+.3g} %' if math.isfinite(slack) else 'met'
        lines.append(f"    {name:<20} {_value(name, c['value']):>22}  limit {c['kind']} "
                     f"{lim:<16} margin {margin:>9}  {'ok' if c['passed'] else 'FAIL'}")
    for key, q in result.evaluation.linear.items():
        lines.append(f'  linear loop at slope {q.slope * 1e6:.4g} um/V ({key}): crossover '
                     f'{q.crossover_hz:.4g} Hz, PM {q.phase_margin_deg:.3g} deg, GM '
                     f'{q.gain_margin_db:.3g} dB, bandwidth -3 dB {q.bandwidth_3db_hz:.4g} Hz, '
                     f'-90 deg {q.bandwidth_90deg_hz:.4g} Hz')
    s = result.evaluation.step.get('sampled')
    if s:
        lines.append(f"  at the control instants only (what a recorded run shows): rise "
                     f"{s['rise_time_s'] * 1e3:.4g} ms, settling {s['settling_time_s'] * 1e3:.4g}"
                     f" ms, overshoot {s['overshoot_percent']:.3g} %, undershoot "
                     f"{s['undershoot_percent']:.3g} %")
    lines.append(('OK: ' if result.feasible else 'NOT MET: ') + result.message)
    return lines


def main(argv=None):
    from rclpy.utilities import remove_ros_args
    argv = remove_ros_args(sys.argv if argv is None else ['tune'] + list(argv))[1:]
    ap = argparse.ArgumentParser(prog='tune', description=__doc__.split('\n')[0])
    ap.add_argument('--model', default=None,
                    help='parameter file with a plant_simulator section (identify --out)')
    ap.add_argument('--out', required=True, help='gains file to write (gains.yaml)')
    ap.add_argument('--rate', type=float, default=10000.0, help='control rate, Hz')
    ap.add_argument('--mode', choices=('pi', 'pi_feedforward'), default='pi',
                    help='loop the gains are for (default pi, the Section 4.4 step)')
    ap.add_argument('--step', type=float, default=tuning.StepTest().amplitude,
                    help='step amplitude at the nozzle, m (default 10 um)')
    ap.add_argument('--t-step', type=float, default=tuning.StepTest().t_step,
                    help='time of the step, s')
    ap.add_argument('--duration', type=float, default=tuning.StepTest().duration,
                    help='length of the step run, s')
    ap.add_argument('--stroke', type=float, default=thesis.CLOSED_LOOP_STROKE_M,
                    help='closed-loop stroke whose hysteresis loop sets the slope range, m')
    ap.add_argument('--phase-margin', type=float, default=tuning.Spec().phase_margin_deg,
                    help='smallest phase margin, deg')
    ap.add_argument('--gain-margin', type=float, default=tuning.Spec().gain_margin_db,
                    help='smallest gain margin, dB')
    ap.add_argument('--target', default='',
                    help='namespace of the pi_controller the file is for ("/**": any)')
    ap.add_argument('--report', default=None, help='also write the report as JSON here')
    from .inputs import check_namespace
    args = ap.parse_args(argv)
    try:
        check_namespace(args.target, '--target')
        plant = load_model(args.model)
        test = tuning.StepTest(args.step, args.t_step, args.duration)
        if not (0.0 <= test.t_step < test.duration and test.amplitude != 0.0):
            raise IdentifyError('need 0 <= --t-step < --duration and a non-zero --step')
        spec = tuning.Spec(phase_margin_deg=args.phase_margin, gain_margin_db=args.gain_margin)
        result = tuning.tune(plant, args.rate, spec, test, args.mode, args.stroke)
    except (IdentifyError, ValueError, OSError) as e:
        print(f'tune: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    comment = '\n'.join([f'Tuned by piezo_flapper_ros tune on {args.model or "the thesis model"}'
                         f' at {args.rate:g} Hz, mode {args.mode}',
                         result.message])
    write_parameter_file(args.out, gains_data(result.gains, args.target), comment)
    for line in report_lines(result):
        print(line)
    print(f'wrote {args.out}')
    if args.report:
        Path(args.report).write_text(json.dumps(_json_safe(result.summary()), indent=2,
                                                sort_keys=True, default=str))
    return EXIT_OK if result.feasible else EXIT_INFEASIBLE


if __name__ == '__main__':
    sys.exit(main())
