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
from pathlib import Path
import sys

from ..core import thesis
from ..core import tuning
from ..executables import strip_ros_args
from ..runner.identify import IdentifyError, json_safe
from ..schema.params_file import write as write_parameter_file
from ..runner.tune import gains_data, load_model, report_lines

EXIT_OK, EXIT_INFEASIBLE, EXIT_BAD_INPUT = 0, 1, 2


def main(argv=None):
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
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
    from ..inputs import check_namespace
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
        Path(args.report).write_text(json.dumps(json_safe(result.summary()), indent=2,
                                                sort_keys=True, default=str))
    return EXIT_OK if result.feasible else EXIT_INFEASIBLE


if __name__ == '__main__':
    sys.exit(main())
