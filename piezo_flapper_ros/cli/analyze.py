"""analyze: the offline report of a recorded run (docs/bags.md).

    ros2 run piezo_flapper_ros analyze <bag> [--out DIR] [options]
    python -m piezo_flapper_ros.cli.analyze <bag> [--out DIR] [options]

Writes report.json, report.md and PNG plots into DIR (default: <bag>_report next to the
bag). A bag that cannot be analysed (missing topic, unknown type, truncated, not a bag)
gives one line on stderr and exit code 2. A killed recorder's bag is first closed in
place, so plain rosbags and mcap readers open it too (--repair-only, --no-repair;
docs/bags.md).
"""

import argparse
import os
from pathlib import Path
import sys

from ..bag.report import analyze_bag
from ..executables import strip_ros_args


def _parser():
    p = argparse.ArgumentParser(prog='analyze', description='Offline report of a recorded '
                                'piezo_flapper_ros run (rosbag2 bag).')
    p.add_argument('bag', help='bag directory (or its .mcap / .db3 file)')
    p.add_argument('--out', help='output directory (default: <bag>_report)')
    p.add_argument('--namespace', help='namespace of the actuator in the bag')
    p.add_argument('--kind', choices=('sine', 'triangle', 'ramp', 'step', 'chirp'),
                   help='reference kind, if the bag does not say')
    p.add_argument('--period', type=float, dest='period_s', help='reference period (s)')
    p.add_argument('--input', dest='input_signal',
                   choices=('reference', 'drive', 'piezo_voltage'))
    p.add_argument('--output', dest='output_signal', choices=('laser', 'strain_gauge'))
    p.add_argument('--sample-rate', type=float, dest='sample_rate_hz',
                   help='analyse samples on this grid only (Hz, 0: every step)')
    p.add_argument('--t-step', type=float, dest='t_step_s', help='step time (s)')
    p.add_argument('--start', type=float, dest='start_s',
                   help="plant time the waveform starts at (s; the reference's start_s)")
    p.add_argument('--close-last-cycle', action='store_true', default=None,
                   help='also analyse the last cycle when no later sample closed it')
    p.add_argument('--no-plots', action='store_true', help='write no PNG files')
    p.add_argument('--no-repair', action='store_true',
                   help="leave a killed recorder's bag as it is (default: close it in place "
                   'first, so plain rosbags and mcap readers open it; docs/bags.md)')
    p.add_argument('--repair-only', action='store_true',
                   help="close a killed recorder's bag in place, analyse nothing")
    return p


def main(argv=None):
    """Console entry point; returns the exit code (0 ok, 2 bad bag, 1 unexpected)."""
    from ..bag.analysis import AnalysisError
    from ..bag.reader import BagError
    from ..inputs import check_namespace, InputError
    # ros2 run may pass ROS arguments; they mean nothing here
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    overrides = {k: getattr(args, k) for k in ('namespace', 'kind', 'period_s', 'input_signal',
                                               'output_signal', 'sample_rate_hz', 't_step_s',
                                               'start_s', 'close_last_cycle')}
    out = args.out or (str(Path(args.bag).resolve()).rstrip('/') + '_report')
    try:
        check_namespace(args.namespace, '--namespace')
        if args.repair_only:
            from ..bag.reader import open_bag, repair_in_place
            done = repair_in_place(args.bag)
            if not done:
                with open_bag(args.bag):
                    pass    # refuses what is not a bag, as the analysis would
            print(f'analyze: {args.bag}: ' + (done or 'closed already, nothing to repair'))
            return 0
        report = analyze_bag(args.bag, out, overrides, plots=not args.no_plots,
                             repair=not args.no_repair)
    except (BagError, AnalysisError, InputError) as e:
        print(f'analyze: {e}', file=sys.stderr)
        return 2
    except Exception as e:   # noqa: BLE001 - a bug, but still no traceback for the user
        print(f'analyze: unexpected error: {type(e).__name__}: {" ".join(str(e).split())}',
              file=sys.stderr)
        if os.environ.get('PFR_DEBUG'):
            raise
        return 1
    passed = sum(1 for r in report['spec'] if r['passed'])
    print(f"analyze: {report['kind']} run, {report['samples']} samples, spec "
          f"{passed}/{len(report['spec'])} passed; report in {out}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
