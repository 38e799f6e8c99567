"""experiment: run one scenario over the real node graph, record it, analyse the bag.

    ros2 run piezo_flapper_ros experiment config/scenarios/table16_10hz_pi_comp.yaml --out out/
    experiment <scenario.yaml> --out <dir> [--processes] [--timeout S] [--profile P]

--profile picks the controller profile (thesis or tuned, of those the scenario lists;
default its first). Run alone, the compensator holds its config's set (Table 12); the
campaign gives it the set identified from its own bare-APA run (docs/campaign.md).

Exit status: 0 all checks pass, 1 a check failed, 2 bad input, 3 the run failed (it
stalled: no step for --timeout s, 120 by default), 4 a node process died (the one line
names it: node, pid, signal; the bag is closed and readable, <out>/<name>/fault.json says
what was recorded; docs/faults.md).
"""

import argparse
import os
import sys

from ..executables import strip_ros_args
from ..runner import scenario as scn
from ..runner.experiment import run, scenario_file, summary_line
from ..runner.graph import NodeDied

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUN_FAILED, EXIT_NODE_DIED = 0, 1, 2, 3, 4


def main(argv=None):
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog='experiment', description=__doc__.split('\n')[0])
    ap.add_argument('scenario', help='scenario YAML file, or the name of an installed one '
                    '(config/scenarios/<name>.yaml)')
    ap.add_argument('--out', required=True, help='output folder; the run goes in <out>/<name>')
    ap.add_argument('--processes', action='store_true',
                    help='one process per node instead of all composed in this one')
    ap.add_argument('--timeout', type=float, default=None,
                    help='the run fails when no step arrives for this long, s')
    ap.add_argument('--profile', choices=scn.PROFILES, default=None,
                    help="controller profile (default: the scenario's first; docs/campaign.md)")
    args = ap.parse_args(argv)
    try:
        sc = scn.load(scenario_file(args.scenario))
        if args.profile is not None and args.profile not in sc.profiles:
            raise scn.ScenarioError(f'{os.path.basename(sc.path)}: profile {args.profile!r} '
                                    f'not in the scenario\'s profiles {sc.profiles}')
        report = run(sc, args.out, args.processes, args.timeout, profile=args.profile)
    except scn.ScenarioError as e:
        print(f'experiment: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except NodeDied as e:
        print(f'experiment: run aborted: {e.line()}', file=sys.stderr)
        return EXIT_NODE_DIED
    except (TimeoutError, RuntimeError, ValueError) as e:
        print(f'experiment: run failed: {e}', file=sys.stderr)
        return EXIT_RUN_FAILED
    print(summary_line(report))
    return EXIT_OK if all(c['passed'] for c in report['checks']) else EXIT_CHECK_FAILED


if __name__ == '__main__':
    sys.exit(main())
