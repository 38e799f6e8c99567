"""analyze: the offline report of a recorded run (docs/bags.md).

    ros2 run piezo_flapper_ros analyze <bag> [--out DIR] [options]
    python -m piezo_flapper_ros.analyze <bag> [--out DIR] [options]

Writes report.json, report.md and PNG plots into DIR (default: <bag>_report next to the
bag). A bag that cannot be analysed (missing topic, unknown type, truncated, not a bag)
gives one line on stderr and exit code 2. A killed recorder's bag is first closed in
place, so plain rosbags and mcap readers open it too (--repair-only, --no-repair;
docs/bags.md).
"""

import argparse
import json
import math
import os
from pathlib import Path
import sys

PLOTS = ('loops.png', 'time.png', 'step.png', 'bode.png')


def analyze_bag(bag_path, out_dir=None, overrides=None, plots=True, repair=False):
    """Analyse the bag at ``bag_path``; write the report files into ``out_dir`` if given.

    ``overrides``: Settings keys (kind, period_s, input_signal, output_signal,
    sample_rate_hz, t_step_s, start_s, namespace, close_last_cycle). ``repair``: first
    close a killed recorder's bag in place (bag.reader.repair_in_place), as the command
    does. Returns the report dict. Raises BagError / AnalysisError with a one-line message.
    """
    from .bag.analysis import analyze
    from .bag.reader import open_bag, repair_in_place
    repaired = repair_in_place(bag_path) if repair else ''
    with open_bag(bag_path) as bag:
        report, data = analyze(bag, overrides)
    if repaired:
        # What was recorded is still a recording that did not end.
        report['bag'].update(complete=False, note=repaired)
    if out_dir is not None:
        write_report(report, data, out_dir, plots)
    return report


def write_report(report, data, out_dir, plots=True):
    """Write report.json, report.md and (``plots``) the PNG figures into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in PLOTS:
        # A re-run must not leave figures of an earlier analysis behind.
        if (out / name).exists():
            (out / name).unlink()
    if plots:
        report['plots'] = _plots(report, data, out)
    with open(out / 'report.json', 'w') as f:
        json.dump(report, f, indent=2, sort_keys=True, allow_nan=False)
        f.write('\n')
    (out / 'report.md').write_text(report_markdown(report))


def _plots(report, data, out):
    from .bag import plots
    s = data['settings']
    unit = data['unit']
    made = []
    if 'loops' in data and data['loops']:
        made.append(plots.plot_loops(out / 'loops.png', data['loops'], unit, s.input_signal,
                                     s.output_signal, data['cycles_total']))
    if data['times'].shape[0] > 1:
        made.append(plots.plot_time(out / 'time.png', data['times'], unit, s.input_signal,
                                    s.output_signal))
    if 'step' in data and data['step']['t'].size > 1:
        st = data['step']
        made.append(plots.plot_step(out / 'step.png', st['t'], st['y'], st['info'],
                                    st['t_step'], s.output_signal))
    if 'bode' in data and data['bode']['f'].size > 1:
        b = data['bode']
        marks = {'-3 dB': report['bandwidth_3db_hz'], '-90 deg': report['phase_90_hz'],
                 'resonance': report['resonance_hz']}
        made.append(plots.plot_bode(out / 'bode.png', b['f'], b['H'], b['coherence'],
                                    b['phase_deg'], unit, marks, b.get('used')))
    return [os.path.basename(p) for p in made]


def _fmt(value, scale=1.0, digits=3):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'n/a'
    return f'{value * scale:.{digits}g}'


def report_markdown(report):
    """Return the report as a short Markdown page (values in um, %, ms, Hz)."""
    lines = [f"# Run report: {report['kind']}", '']
    bag = report['bag']
    closed = '' if bag.get('complete') else f" (not closed: {bag.get('note')})"
    lines.append(f"Bag: `{bag.get('path')}`{closed}")
    ri = report['run_info']
    lines.append(f"Package {ri.get('package', '?')} {ri.get('version', '?')}, "
                 f"git {ri.get('git_revision') or 'unknown'}; {report['samples']} samples.")
    lines += ['', _settings_line(report), '']
    rows = []
    if report['kind'] in ('sine', 'triangle', 'ramp'):
        for key, label, scale, unit in (
                ('hysteresis_percent', 'hysteresis', 1.0, '%'),
                ('hysteresis_input_axis_percent', 'hysteresis (input axis)', 1.0, '%'),
                ('max_tracking_error_m', 'max tracking error', 1e6, 'um'),
                ('rms_tracking_error_m', 'rms tracking error', 1e6, 'um'),
                ('peak_to_peak_m', 'peak to peak', 1e6, 'um')):
            fig = report[key]
            per = ', '.join(_fmt(v, scale) for v in fig['per_cycle'])
            rows.append(f"| {label} | {_fmt(fig['mean'], scale)} {unit} | "
                        f"{_fmt(fig['max'], scale)} {unit} | {per} |")
        lines += ['| figure | inner-cycle mean | max | per cycle |', '|---|---|---|---|']
        lines += rows
        online = report.get('online_analysis')
        if online:
            lines += ['', _online_line(online)]
    elif report['kind'] == 'step':
        lines += ['| figure | value |', '|---|---|',
                  f"| rise time | {_fmt(report['rise_time_s'], 1e3)} ms |",
                  f"| settling time (1 %) | {_fmt(report['settling_time_s'], 1e3)} ms |",
                  f"| overshoot | {_fmt(report['overshoot_percent'])} % |",
                  f"| undershoot | {_fmt(report['undershoot_percent'])} % |"]
    else:
        lines += ['| figure | value |', '|---|---|',
                  f"| -3 dB bandwidth | {_fmt(report['bandwidth_3db_hz'])} Hz |",
                  f"| -90 deg crossing | {_fmt(report['phase_90_hz'])} Hz |",
                  f"| resonance | {_fmt(report['resonance_hz'])} Hz |"]
        note = (report.get('chirp') or {}).get('note')
        if note:
            lines += ['', f'Resonance: {note}.']
    lines += _beyond_thesis_lines(report)
    lines += ['', '## Specification', '', '| criterion | limit | measured | passed | margin |',
              '|---|---|---|---|---|']
    for row in report['spec']:
        lines.append(f"| {row['name']} | {_fmt(row['limit'])} | {_fmt(row['measured'])} | "
                     f"{'yes' if row['passed'] else 'no'} | {_fmt(row['margin'])} |")
    if report['problems']:
        lines += ['', '## Problems', ''] + [f'- {p}' for p in report['problems']]
    if report['plots']:
        lines += ['', '## Plots', ''] + [f'![{p}]({p})' for p in report['plots']]
    return '\n'.join(lines) + '\n'


def _settings_line(report):
    """Return the settings that apply to this kind of run (issue 21: no chirp period)."""
    s = report['settings']
    rate = s['sample_rate_hz']
    parts = [f"input {s['input_signal']}", f"output {s['output_signal']}",
             f'sample rate {rate:g} Hz' if rate > 0.0 else 'every step analysed']
    kind = report['kind']
    if kind in ('sine', 'triangle', 'ramp'):
        parts.append(f"period {_fmt(s['period_s'])} s")
    elif kind == 'step':
        parts.append(f"t_step {s['t_step_s']:g} s")
    elif kind == 'chirp':
        if s.get('f0_hz') is not None and s.get('f1_hz') is not None:
            parts.append(f"sweep {s['f0_hz']:g}-{s['f1_hz']:g} Hz")
        band = (report.get('chirp') or {}).get('band_hz')
        parts.append(f'bins used {band[0]:.4g}-{band[1]:.4g} Hz with coherence >= 0.9'
                     if band else 'bins used: coherence >= 0.9 (sweep band unknown)')
    if s['start_s']:
        parts.append(f"start_s {s['start_s']:g} s")
    return 'Settings: ' + ', '.join(parts) + '.'


def _online_line(online):
    compared = online.get('compared', online['cycles'])
    if compared == 0:
        verdict = 'none of them in the offline analysis, nothing compared'
    else:
        verdict = (('agrees' if online['agrees'] else 'DIFFERS')
                   + f" on {compared} (max relative difference "
                   f"{online['max_relative_difference']:.2g})")
    line = f"Online analyzer: {online['cycles']} cycles, {verdict}."
    only = online.get('online_only') or []
    if only:
        line += (f" Cycle{'s' if len(only) > 1 else ''} {', '.join(map(str, only))}: online "
                 'only (not complete in the bag: it joined mid-run).')
    return line


def _beyond_thesis_lines(report):
    # Issue 10's figures, in runs that have them (bag.analysis module docstring).
    rows = []
    if 'drive_mode' in report:
        rows += [f"| last drive mode | {report['drive_mode']} |",
                 f"| hand-overs | {_fmt(report.get('handovers'))} |",
                 f"| largest hand-over step | {_fmt(report.get('handover_max_step_v'))} V |",
                 f"| drive frequency estimate | {_fmt(report.get('drive_f_hz'))} Hz |"]
    if 'estimate_count' in report:
        rows += [f"| compensator estimates | {report['estimate_count']} |"]
        rows += [f"| final estimate {k} | {_fmt(report.get(f'estimate_{k}'), digits=4)} |"
                 for k in ('A', 'B', 'C', 'd')]
    if not rows:
        return []
    return ['', '## Beyond the thesis', '', '| figure | value |', '|---|---|'] + rows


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
    from .bag.analysis import AnalysisError
    from .bag.reader import BagError
    from .inputs import check_namespace, InputError
    argv = list(sys.argv[1:] if argv is None else argv)
    if '--ros-args' in argv:   # ros2 run may pass ROS arguments; they mean nothing here
        argv = argv[:argv.index('--ros-args')]
    args = _parser().parse_args(argv)
    overrides = {k: getattr(args, k) for k in ('namespace', 'kind', 'period_s', 'input_signal',
                                               'output_signal', 'sample_rate_hz', 't_step_s',
                                               'start_s', 'close_last_cycle')}
    out = args.out or (str(Path(args.bag).resolve()).rstrip('/') + '_report')
    try:
        check_namespace(args.namespace, '--namespace')
        if args.repair_only:
            from .bag.reader import open_bag, repair_in_place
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
