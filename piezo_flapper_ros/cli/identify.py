"""identify: fit the Bouc-Wen stack and the linear dynamics from recorded bags.

    ros2 run piezo_flapper_ros identify <bag> [<bag>...] --out params.yaml [options]

Positional bags are open-loop hysteresis runs (sine, triangle, ramp of the piezo voltage);
bags whose recorded scenario is a chirp or a step, and those given with --dynamics, give
the mode frequency, damping ratio and static gain. --validate bags are held out: the final
model is only evaluated on them. params.yaml is a ROS 2 parameter file keyed by node
(/plant_simulator, /bouc_wen_compensator; --target sets the namespace) for --ros-args
--params-file or `ros2 param load`; a running compensator accepts the whole set live.
--per-frequency also writes one file per run (Table 15) and reports how the parameters
drift with frequency.
Exit status: 0 fitted, 1 fitted but a check failed (held-out error, invertibility),
2 bad input.
"""

import argparse
import json
from pathlib import Path
import sys

from ..core.plant import PlantParams
from ..executables import strip_ros_args
from ..runner.identify import (DYNAMIC_KINDS, identify, IdentifyError, json_safe, load_run,
                               parameter_comment, parameter_data, per_frequency_path,
                               report_lines, SENSORS)
from ..schema.params_file import write as write_parameter_file

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def main(argv=None):
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog='identify', description=__doc__.split('\n')[0])
    ap.add_argument('bags', nargs='+', help='open-loop hysteresis runs (bag directories)')
    ap.add_argument('--out', required=True, help='parameter file to write (params.yaml)')
    ap.add_argument('--dynamics', action='append', default=[],
                    help='a chirp or step run for the mode (repeatable; the first is used)')
    ap.add_argument('--validate', action='append', default=[],
                    help='a held-out run the final model is checked on (repeatable)')
    ap.add_argument('--per-frequency', action='store_true',
                    help='also fit each run alone and report the drift with frequency')
    ap.add_argument('--fit-n', action='store_true', help='fit the exponent n too (else 1)')
    ap.add_argument('--stroke-gain', type=float, default=None,
                    help='nozzle metres per metre of free stroke (default: the design '
                         f'value coupling x lever = {PlantParams().stroke_gain:.4g})')
    ap.add_argument('--sensor', choices=SENSORS, default='laser',
                    help='displacement of the hysteresis runs (default laser)')
    ap.add_argument('--dynamics-sensor', choices=SENSORS, default='strain_gauge',
                    help='displacement of the dynamics runs (default strain_gauge, read '
                         'every control step)')
    ap.add_argument('--sensor-rate', type=float, default=None,
                    help='sample rate of the hysteresis runs\' sensor, Hz (default: from the '
                         'bag, else every sample)')
    ap.add_argument('--namespace', default='', help='namespace of the actuator in the bags')
    ap.add_argument('--target', default=None,
                    help='namespace of the nodes the file is for (default: --namespace; '
                         '"/**" for any, read by --params-file but not by ros2 param load)')
    ap.add_argument('--report', default=None, help='also write the report as JSON here')
    from ..inputs import check_namespace
    args = ap.parse_args(argv)
    try:
        check_namespace(args.namespace, '--namespace')
        check_namespace(args.target, '--target')
        hyst, dyn_runs = [], []
        for path in args.bags:
            run = load_run(path, args.sensor, args.sensor_rate, args.namespace)
            if run.kind in DYNAMIC_KINDS:
                dyn_runs.append(load_run(path, args.dynamics_sensor, None, args.namespace))
            else:
                hyst.append(run)
        dyn_runs += [load_run(p, args.dynamics_sensor, None, args.namespace)
                     for p in args.dynamics]
        held = [load_run(p, args.sensor, args.sensor_rate, args.namespace)
                for p in args.validate]
        report, fit, dyn, per = identify(hyst, dyn_runs, held, args.stroke_gain,
                                         args.fit_n, args.per_frequency)
    except (IdentifyError, ValueError) as e:
        print(f'identify: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out)
    sources = [Path(p).name for p in args.bags + args.dynamics]
    target = args.namespace if args.target is None else args.target
    write_parameter_file(out, parameter_data(fit, dyn, namespace=target),
                         parameter_comment(fit, dyn, sources))
    report['parameter_files'] = [str(out)]
    for i, (run, f) in enumerate(per):
        path = per_frequency_path(out, run, i)
        write_parameter_file(path, parameter_data(f, dyn, namespace=target),
                             parameter_comment(f, dyn, [run.label]))
        report['parameter_files'].append(str(path))
    for line in report_lines(report):
        print(line)
    print('wrote ' + ', '.join(report['parameter_files']))
    if args.report:
        Path(args.report).write_text(json.dumps(json_safe(report), indent=2, sort_keys=True))
    ok = fit.invertibility_margin > 0.0 and all(q['passed'] for q in report['validation'])
    return EXIT_OK if ok else EXIT_CHECK_FAILED


if __name__ == '__main__':
    sys.exit(main())
