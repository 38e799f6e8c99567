"""campaign: the thesis's chapter 4 test campaign over the node graph, side by side.

    ros2 run piezo_flapper_ros campaign --out out/campaign [--full] [--processes]

Runs every scenario of config/scenarios/ (the quick subset, `quick: true`, by default;
all of them with --full) through `experiment`, each recorded and analysed in its own
sub-folder, then writes campaign.md and campaign.json: for each thesis figure the
thesis value, ours, the difference and the verdict of each check, and an index of
the plots. Progress goes to the terminal from the first second (one updating line) or,
when the output is not a terminal, as plain lines: one as each run starts, one every
30 s while it runs, one with its verdict. The time left counts a fixed cost per run and
a cost per step, both measured on the runs done.
"""

import argparse
import os
import sys
import time

from ..executables import strip_ros_args
from ..runner import scenario as scn
from ..runner.campaign import (choose, plan_steps, Progress, run_plan, RunFailed, runs_of,
                               with_identification, write_summary)
from .experiment import EXIT_BAD_INPUT, EXIT_CHECK_FAILED, EXIT_OK, EXIT_RUN_FAILED


def main(argv=None):
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog='campaign', description=__doc__.split('\n')[0])
    ap.add_argument('--out', required=True, help='output folder (must not hold earlier runs)')
    ap.add_argument('--full', action='store_true', help='all scenarios, not the quick subset')
    ap.add_argument('--processes', action='store_true', help='one process per node')
    ap.add_argument('--scenarios', default=None, help='folder of scenario files')
    ap.add_argument('--only', nargs='*', default=None, help='run only these scenario names')
    args = ap.parse_args(argv)
    try:
        paths, chosen = choose(args.scenarios, args.full, args.only)
        chosen = with_identification(paths, chosen)
    except (scn.ScenarioError, FileNotFoundError) as e:
        print(f'campaign: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    os.makedirs(args.out, exist_ok=True)
    plan = runs_of(chosen)
    total = plan_steps(plan)
    progress = Progress(total, len(plan))
    print(f"campaign: {len(plan)} {'runs' if len(plan) > 1 else 'run'} "
          f"({'full' if args.full else 'quick subset' if not args.only else 'chosen'}), "
          f'{total:,} lockstep steps; output in {args.out}', flush=True)
    t0 = time.monotonic()
    try:
        reports, identification = run_plan(plan, args.out, args.processes, progress)
    except RunFailed as e:
        print(f'campaign: {e}', file=sys.stderr)
        return EXIT_RUN_FAILED
    summary = write_summary(args.out, reports, args.full, args.processes,
                            time.monotonic() - t0, identification, chosen)
    print(f"campaign: {'PASS' if summary['passed'] else 'FAIL'}: {len(reports)} runs, "
          f"{summary['wall_time_s']:.0f} s; see {os.path.join(args.out, 'campaign.md')}")
    return EXIT_OK if summary['passed'] else EXIT_CHECK_FAILED


if __name__ == '__main__':
    sys.exit(main())
