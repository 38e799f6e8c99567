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
import glob
import os
import sys
import time

from ..executables import strip_ros_args
from ..runner import experiment, scenario as scn
from ..runner.campaign import (identified_compensator, Progress, runs_of, scenario_dir, select,
                               write_summary)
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
        paths = glob.glob(os.path.join(args.scenarios or scenario_dir(), '*.yaml'))
        chosen = select(paths, args.full or bool(args.only))
        if args.only:
            chosen = [s for s in chosen if s.name in args.only]
            missing = set(args.only) - {s.name for s in chosen}
            if missing:
                raise scn.ScenarioError(f'no scenario named {", ".join(sorted(missing))}')
        if not chosen:
            raise scn.ScenarioError('no scenario selected')
    except (scn.ScenarioError, FileNotFoundError) as e:
        print(f'campaign: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    # Every compensator comes from an identification run: run each one a chosen run needs.
    needed = {scn.model_for(s, p) for s in chosen for p in s.profiles}
    have = {s.identified_model for s in chosen if s.identifies}
    for model in sorted(needed - have):
        ident = [s for s in select(paths, True) if s.identifies and s.identified_model == model]
        if not ident:
            print(f'campaign: no identification scenario for {model} (identifies: true, '
                  f'identified_model: {model})', file=sys.stderr)
            return EXIT_BAD_INPUT
        chosen = ident[:1] + chosen
    os.makedirs(args.out, exist_ok=True)
    plan = runs_of(chosen)
    total = 0
    for s, p in plan:
        _, _, ref = experiment.prepare(s, p)
        total += int(round(ref.duration * scn.for_profile(s, p).control_rate_hz))
    progress = Progress(total, len(plan))
    print(f"campaign: {len(plan)} {'runs' if len(plan) > 1 else 'run'} "
          f"({'full' if args.full else 'quick subset' if not args.only else 'chosen'}), "
          f'{total:,} lockstep steps; output in {args.out}', flush=True)
    reports = []
    identification = {}
    t0 = time.monotonic()
    for i, (s, p) in enumerate(plan, 1):
        _, _, ref = experiment.prepare(s, p)
        progress.started(i, len(plan), s)

        def on_progress(t, i=i, s=s, ref=ref):
            progress.update(i, len(plan), s, t, ref.duration, s.control_rate_hz)

        comp = identification.get(scn.model_for(s, p), {}).get('values')
        try:
            report = experiment.run(s, args.out, args.processes, on_progress=on_progress,
                                    profile=p, compensator=comp)
            if s.identifies and s.identified_model not in identification:
                values, fit = identified_compensator(
                    os.path.join(args.out, report['scenario']), s.identified_model)
                identification[s.identified_model] = {'run': report['scenario'],
                                                      'values': values, 'fit': fit}
        except (scn.ScenarioError, TimeoutError, RuntimeError, ValueError) as e:
            print(f'campaign: {s.name}: run failed: {e}', file=sys.stderr)
            return EXIT_RUN_FAILED
        reports.append(report)
        progress.finished(i, len(plan), report)
    summary = write_summary(args.out, reports, args.full, args.processes,
                            time.monotonic() - t0, identification)
    print(f"campaign: {'PASS' if summary['passed'] else 'FAIL'}: {len(reports)} runs, "
          f"{summary['wall_time_s']:.0f} s; see {os.path.join(args.out, 'campaign.md')}")
    return EXIT_OK if summary['passed'] else EXIT_CHECK_FAILED


if __name__ == '__main__':
    sys.exit(main())
