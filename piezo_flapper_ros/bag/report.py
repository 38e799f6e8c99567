"""The offline report of a recorded run: report.json, report.md and plots (docs/bags.md).

The analyze tool (cli/analyze.py) and the experiment runner both write it through
analyze_bag.
"""

import json
import math
import os
from pathlib import Path

PLOTS = ('loops.png', 'time.png', 'step.png', 'bode.png')


def analyze_bag(bag_path, out_dir=None, overrides=None, plots=True, repair=False):
    """Analyse the bag at ``bag_path``; write the report files into ``out_dir`` if given.

    ``overrides``: Settings keys (kind, period_s, input_signal, output_signal,
    sample_rate_hz, t_step_s, start_s, namespace, close_last_cycle). ``repair``: first
    close a killed recorder's bag in place (bag.reader.repair_in_place), as the command
    does. Returns the report dict. Raises BagError / AnalysisError with a one-line message.
    """
    from .analysis import analyze
    from .reader import open_bag, repair_in_place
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
    from . import plots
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
