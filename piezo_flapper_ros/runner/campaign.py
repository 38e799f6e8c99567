"""The campaign runner: the scenarios of config/scenarios/ through `experiment`, side by side.

The campaign tool (cli/campaign.py) is its command line; its docstring says what a
campaign writes and how it reports progress.
"""

import glob
import json
import math
import os
import sys
import time

from .. import config_path
from . import experiment, scenario as scn


def scenario_dir():
    """config/scenarios in the source tree, else the installed share/ copy."""
    return config_path('scenarios')


def select(paths, full):
    scenarios = [scn.load(p) for p in sorted(paths)]
    return [s for s in scenarios if full or s.quick]


def identified_compensator(report_dir, model='bare_apa'):
    """Fit the compensator's Bouc-Wen set to an identification run's bag (issue 18).

    ``model`` 'bare_apa': the bare APA (stroke gain 1: the laser sees the free stroke),
    as Table 12 was made (Section 3.4.5); 'assembly': the mounted assembly, the laser at
    the nozzle point, the design stroke gain (coupling x lever, Section 3.5.2 and Table
    13). `identify` fits it as it fits any open-loop bag. Returns the bouc_wen_* values
    for the compensator and the fit's summary.
    """
    from . import identify
    from ..core.plant import PlantParams
    run = identify.load_run(os.path.join(report_dir, 'bag'))
    gain = 1.0 if model == 'bare_apa' else PlantParams().stroke_gain
    report, fit, _, _ = identify.identify([run], stroke_gain=gain)
    p = fit.params
    values = {f'bouc_wen_{k}': float(getattr(p, k)) for k in ('A', 'B', 'C', 'd', 'n')}
    return values, report['fit']


class RunFailed(RuntimeError):
    """A campaign run that failed; the message names the scenario."""


def choose(folder, full=False, only=None):
    """Return (scenario paths of `folder`, the scenarios chosen from them).

    The quick subset by default; every scenario with `full`; `only` names the ones to
    run. ScenarioError (FileNotFoundError for no config/) with a one-line reason.
    """
    paths = glob.glob(os.path.join(folder or scenario_dir(), '*.yaml'))
    chosen = select(paths, full or bool(only))
    if only:
        chosen = [s for s in chosen if s.name in only]
        missing = set(only) - {s.name for s in chosen}
        if missing:
            raise scn.ScenarioError(f'no scenario named {", ".join(sorted(missing))}')
    if not chosen:
        raise scn.ScenarioError('no scenario selected')
    return paths, chosen


def with_identification(paths, chosen):
    """Return `chosen` with, first, an identification run for each compensator it needs.

    Every compensator comes from an identification run; ScenarioError when `paths`
    holds none for a model.
    """
    needed = {scn.model_for(s, p) for s in chosen for p in s.profiles}
    have = {s.identified_model for s in chosen if s.identifies}
    for model in sorted(needed - have):
        ident = [s for s in select(paths, True) if s.identifies and s.identified_model == model]
        if not ident:
            raise scn.ScenarioError(f'no identification scenario for {model} (identifies: '
                                    f'true, identified_model: {model})')
        chosen = ident[:1] + chosen
    return chosen


def plan_steps(plan):
    """Return the lockstep steps of the (scenario, profile) runs of `plan`."""
    total = 0
    for s, p in plan:
        _, _, ref = experiment.prepare(s, p)
        total += int(round(ref.duration * scn.for_profile(s, p).control_rate_hz))
    return total


def run_plan(plan, out, processes=False, progress=None):
    """Run each (scenario, profile) of `plan` into `out`; return (reports, identification).

    An identification run's fit becomes the compensator of the later runs of its model.
    `progress` (a Progress) hears each start, step and verdict. RunFailed names the
    scenario of the first run that fails.
    """
    reports = []
    identification = {}
    for i, (s, p) in enumerate(plan, 1):
        _, _, ref = experiment.prepare(s, p)
        if progress is not None:
            progress.started(i, len(plan), s)

        def on_progress(t, i=i, s=s, ref=ref):
            if progress is not None:
                progress.update(i, len(plan), s, t, ref.duration, s.control_rate_hz)

        comp = identification.get(scn.model_for(s, p), {}).get('values')
        try:
            report = experiment.run(s, out, processes, on_progress=on_progress,
                                    profile=p, compensator=comp)
            if s.identifies and s.identified_model not in identification:
                values, fit = identified_compensator(
                    os.path.join(out, report['scenario']), s.identified_model)
                identification[s.identified_model] = {'run': report['scenario'],
                                                      'values': values, 'fit': fit}
        except (scn.ScenarioError, TimeoutError, RuntimeError, ValueError) as e:
            raise RunFailed(f'{s.name}: run failed: {e}') from None
        reports.append(report)
        if progress is not None:
            progress.finished(i, len(plan), report)
    return reports, identification


def runs_of(chosen):
    """(scenario, profile) pairs in campaign order: the identification run(s) first."""
    ordered = sorted(chosen, key=lambda s: not s.identifies)
    return [(s, p) for s in ordered for p in s.profiles]


class Progress:
    """One updating status line on a terminal; a plain line every `plain_period_s` elsewhere.

    The time left is modelled as a fixed cost per run (starting the graph, waiting for
    it, analysing the bag) plus a cost per lockstep step, each measured on the runs done
    so far. Steps alone ran short (issue 21): a run's fixed ~5-10 s were spread over its
    steps, and the later runs of the quick subset have fewer.
    """

    def __init__(self, total_steps, total_runs=1, stream=sys.stdout, clock=time.monotonic,
                 plain_period_s=30.0):
        self.stream = stream
        self.tty = stream.isatty()
        self.clock = clock
        self.total = max(1, total_steps)
        self.runs = max(1, total_runs)
        self.done_steps = 0
        self.done_runs = 0
        self.t0 = clock()
        self.plain_period_s = plain_period_s
        self._last_plain = self.t0
        self._run_t0 = None
        self._step_t0 = None        # wall time of the run's first progress call
        self._step_t1 = None        # and of its latest
        self._stepping_s = 0.0      # wall time of the stepping of the runs done
        self._overhead_s = 0.0      # the rest of their wall time

    def eta(self, current_steps):
        """Seconds left, nan while nothing is measured yet."""
        done = self.done_steps + current_steps
        stepping = self._stepping_s + self._current_stepping()
        if done <= 0 or stepping <= 0.0:
            return math.nan
        left = stepping / done * (self.total - done)
        runs_left = self.runs - self.done_runs
        if self.done_runs:
            per_run = self._overhead_s / self.done_runs
            # The run in progress has paid its start already, not its analysis: half.
            left += per_run * (runs_left - (0.5 if self._step_t0 is not None else 0.0))
        return max(0.0, left)

    def _current_stepping(self):
        if self._step_t0 is None:
            return 0.0
        return self._step_t1 - self._step_t0

    def started(self, i, n, sc):
        """Say at once which run starts (its graph takes seconds to come up)."""
        self._run_t0 = self.clock()
        self._step_t0 = self._step_t1 = None
        line = f'[{i}/{n}] {sc.name}: starting the graph'
        if self.tty:
            self.stream.write('\r' + line[:120].ljust(120))
        else:
            self.stream.write(line + '\n')
            self._last_plain = self._run_t0
        self.stream.flush()

    def update(self, i, n, sc, t_sim, t_end, rate):
        now = self.clock()
        if self._step_t0 is None:
            self._step_t0 = now
        self._step_t1 = now
        eta = self.eta(t_sim * rate)
        left = f'~{eta:.0f} s left' if math.isfinite(eta) else 'time left after the first run'
        line = (f'[{i}/{n}] {sc.name}: sim {t_sim:.3f}/{t_end:.3f} s, wall '
                f'{now - self.t0:.0f} s, {left}')
        if self.tty:
            self.stream.write('\r' + line[:120].ljust(120))
        elif now - self._last_plain >= self.plain_period_s:
            self._last_plain = now
            self.stream.write(line + '\n')
        else:
            return
        self.stream.flush()

    def finished(self, i, n, report):
        now = self.clock()
        stepping = self._current_stepping()
        if self._run_t0 is not None:
            self._overhead_s += max(0.0, now - self._run_t0 - stepping)
        self._stepping_s += stepping
        self._step_t0 = self._step_t1 = None
        self.done_steps += report['steps']
        self.done_runs += 1
        line = f'[{i}/{n}] ' + experiment.summary_line(report)
        eta = self.eta(0)
        if self.tty:
            self.stream.write('\r' + ' ' * 120 + '\r')
        self.stream.write(line + (f'; ~{eta:.0f} s left' if i < n and math.isfinite(eta)
                                  else '') + '\n')
        self.stream.flush()


def _main_figures(report):
    """Return the thesis figures of this run: [(metric, thesis, ours)].

    A `thesis`-profile run's hysteresis is its thesis reading (docs/bags.md).
    """
    rows = []
    for metric, thesis_value in report.get('thesis', {}).items():
        key = metric
        if metric == 'hysteresis_percent' and report.get('profile') == 'thesis':
            key = 'hysteresis_thesis_percent'
        ours = report.get(key)
        if isinstance(ours, dict):
            ours = ours.get('mean')
        rows.append((metric, thesis_value,
                     float(ours) if isinstance(ours, (int, float)) else math.nan))
    return rows


def _mean(report, key):
    v = report.get(key)
    v = v.get('mean') if isinstance(v, dict) else v
    return float(v) if isinstance(v, (int, float)) else math.nan


def side_by_side(entries, scenarios):
    """Rows of the thesis | thesis profile | tuned profile table: one per scenario figure.

    Each profile cell lists (run, ours, passed) of that profile's runs; `differences` is
    the scenario's account of why its figures are not the thesis's.
    """
    by_run = {experiment.run_name(s, p): s for s in scenarios for p in s.profiles}
    rows, index = [], {}
    for e in entries:
        sc = by_run.get(e['scenario'])
        for fig in e['figures']:
            key = (sc.name if sc else e['scenario'], fig['metric'])
            if key not in index:
                index[key] = len(rows)
                rows.append({'scenario': key[0], 'reproduces': e['reproduces'],
                             'metric': fig['metric'], 'thesis': fig['thesis'],
                             'thesis_profile': [], 'tuned_profile': [],
                             'differences': sc.differences if sc else ''})
            cell = 'tuned_profile' if e['profile'] == 'tuned' else 'thesis_profile'
            rows[index[key]][cell].append({'run': e['scenario'], 'ours': fig['ours'],
                                           'passed': e['passed']})
    return rows


def _cell(runs):
    return '; '.join(f"{_fmt(r['ours'])} {'✔' if r['passed'] else '✘'}" for r in runs) or '—'


def write_summary(out_dir, reports, full, processes, wall, identification=None,
                  scenarios=()):
    entries = []
    for r in reports:
        figures = [{'metric': m, 'thesis': t, 'ours': o,
                    'difference': (o - t) if math.isfinite(o) else None}
                   for m, t, o in _main_figures(r)]
        plots = sorted(os.path.relpath(p, out_dir)
                       for p in glob.glob(os.path.join(out_dir, r['scenario'], '*.png')))
        entries.append({'scenario': r['scenario'], 'reproduces': r['reproduces'],
                        'profile': r.get('profile', ''),
                        'hysteresis_thesis_percent': _mean(r, 'hysteresis_thesis_percent'),
                        'hysteresis_binned_percent': _mean(r, 'hysteresis_percent'),
                        'figures': figures, 'checks': r['checks'],
                        'passed': all(c['passed'] for c in r['checks']),
                        'wall_time_s': r['wall_time_s'], 'steps': r['steps'],
                        'plots': plots})
    table = side_by_side(entries, scenarios)
    summary = {'full': full, 'processes': processes, 'wall_time_s': wall,
               'passed': all(e['passed'] for e in entries), 'runs': entries,
               'identified_compensators': identification or {}, 'side_by_side': table}
    with open(os.path.join(out_dir, 'campaign.json'), 'w') as f:
        json.dump(summary, f, indent=2, sort_keys=True, default=experiment._json_default)
    lines = ['# Thesis campaign on the simulator', '',
             f"{'Full' if full else 'Quick'} campaign, nodes "
             f"{'in separate processes' if processes else 'composed in one process'}, "
             f'{len(entries)} runs in {wall:.0f} s wall time. '
             f"Overall: **{'PASS' if summary['passed'] else 'FAIL'}**.", '',
             '## Thesis, thesis profile, tuned profile', '',
             "Per figure: the thesis's value, the thesis profile's (the thesis's PI, its "
             'reading of hysteresis) and the tuned profile\'s (`tune` on the identified '
             "model, the project's binned reading), ✔/✘ the run's checks, and why they "
             "differ (the scenario's `differences`; docs/campaign.md section 0).", '',
             '| scenario | figure | thesis | thesis profile | tuned profile | why they differ |',
             '|---|---|---|---|---|---|']
    for row in table:
        lines.append(f"| {row['scenario']} | {row['metric']} | {_fmt(row['thesis'])} | "
                     f"{_cell(row['thesis_profile'])} | {_cell(row['tuned_profile'])} | "
                     f"{row['differences'].replace('|', '/')} |")
    lines += ['', '## Runs', '',
              '| run | profile | reproduces | figure | thesis | ours | difference | '
              'hysteresis thesis reading / binned | checks |',
              '|---|---|---|---|---|---|---|---|---|']
    for e in entries:
        checks = '; '.join(
            f"{'✔' if c['passed'] else '✘'} {c['metric']} "
            f"{'≤' if 'max' in c else '≥'} {c.get('max', c.get('min'))} ({c['source']})"
            for c in e['checks'])
        for k, fig in enumerate(e['figures'] or [{'metric': '', 'thesis': '', 'ours': math.nan,
                                                  'difference': None}]):
            diff = fig['difference']
            lines.append(
                f"| {e['scenario'] if k == 0 else ''} | {e['profile'] if k == 0 else ''} | "
                f"{e['reproduces'] if k == 0 else ''} | "
                f"{fig['metric']} | {_fmt(fig['thesis'])} | {_fmt(fig['ours'])} | "
                f"{_fmt(diff)} | {_fmt(e['hysteresis_thesis_percent'])} / "
                f"{_fmt(e['hysteresis_binned_percent'])} | {checks if k == 0 else ''} |")
    lines += ['', '## Plots', '']
    for e in entries:
        if e['plots']:
            links = ', '.join(f'[{os.path.basename(p)}]({p})' for p in e['plots'])
            lines.append(f"- {e['scenario']}: {links}")
    if identification:
        lines += ['', '## Compensator', '',
                  "Every run's compensator holds a set `identify` fitted to an open-loop 1 Hz "
                  "triangle run, never the plant's own: the bare APA's (Section 3.4.5, Table "
                  "12) for the thesis profile, the one the scenario's tuned_model names for "
                  'the tuned profile (docs/campaign.md section 0).', '']
        for model, ident in sorted(identification.items()):
            lines.append(f'- {model}: ' + ', '.join(
                f'{k} {v:.6g}' for k, v in ident['values'].items()) + f" (from {ident['run']})")
    lines += ['', 'Where a figure cannot match, the scenario file and docs/model.md say why.']
    with open(os.path.join(out_dir, 'campaign.md'), 'w') as f:
        f.write('\n'.join(lines) + '\n')
    return summary


def _fmt(v):
    if isinstance(v, float):
        return 'n/a' if not math.isfinite(v) else f'{v:.4g}'
    return '' if v is None else str(v)
