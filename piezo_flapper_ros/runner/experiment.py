"""The experiment runner: one scenario over the real node graph, recorded and analysed.

--profile picks the controller profile (thesis or tuned, of those the scenario lists;
default its first). Run alone, the compensator holds its config's set (Table 12); the
campaign gives it the set identified from its own bare-APA run (docs/campaign.md).

No launch file: the runner starts the five nodes itself (composed in one process, or one
process each with --processes), waits for the whole graph, records every topic into
<out>/<name>/bag, starts the held plant over its parameter service, runs the scenario in
simulated time, stops everything and analyses the bag into report.json/report.md/plots.
The experiment tool (cli/experiment.py) is its command line.
"""

import json
import math
import os
import threading
import time

import numpy as np

from . import scenario as scn
from .graph import Client, Collector, Graph, graph_parameters, NodeDied
from .lockstep import run_lockstep

# After the run (or a death) the recorder may still be taking messages from its queues:
# it is given this long to catch up with what the runner itself received.
DRAIN_TIMEOUT_S = 5.0


def _reference(params):
    from ..schema.reference_generator import reference_from, SPECS
    values = {s.name: s.default for s in SPECS}
    values.update(params.get('reference_generator', {}))
    return reference_from(values)


def prepare(sc, profile=None, compensator=None):
    """Per-node parameters and run settings for a scenario (no ROS needed).

    ``profile`` (default: the scenario's first) and ``compensator`` (bouc_wen_* values)
    go to scenario.node_parameters.
    """
    profile = profile or sc.profiles[0]
    sc = scn.for_profile(sc, profile)
    nodes = scn.node_parameters(sc, profile, compensator)
    try:
        ref = _reference(nodes)
    except ValueError as e:
        raise scn.ScenarioError(f'{os.path.basename(sc.path)}: nodes.reference_generator: '
                                f'{e}') from None
    plant = nodes.setdefault('plant_simulator', {})
    start = float(nodes.get('reference_generator', {}).get('start_s', 0.0))
    plant.setdefault('duration_s', start + float(ref.duration))
    analyzer = nodes.setdefault('hysteresis_analyzer', {})
    analyzer.setdefault('start_s', start)
    # The runner prints the scenario's own checks: a run meant to exceed Table 5's 3 %
    # would otherwise log a WARN per cycle (the WARN status is in the bag either way).
    analyzer.setdefault('warn_period_s', 0.0)
    if ref.period is not None:
        analyzer.setdefault('period_s', float(ref.period))
    else:
        # Not periodic: one "cycle" spans the run, so the online analyzer stays quiet.
        analyzer.setdefault('period_s', float(ref.duration) * 2.0)
    # The recorder (below) is the one listener, on `reference` too.
    params = graph_parameters(nodes, sc.control_rate_hz, sc.time_mode, listeners=1,
                              reference_listeners=1)
    # The offline analysis's settings (docs/bags.md): the same as the online analyzer's.
    analysis = {'kind': ref.kind, 'scenario_analysis': sc.analysis['kind'],
                'period_s': analyzer['period_s'],
                'input_signal': analyzer.get('input_signal', 'reference'),
                'output_signal': analyzer.get('output_signal', 'laser'),
                'sample_rate_hz': analyzer.get('sample_rate_hz', 1000.0),
                'duration_s': float(ref.duration), 'unit': ref.unit,
                'start_s': analyzer['start_s'],
                'sim_time': sc.time_mode == 'lockstep'}
    if ref.kind == 'step':
        analysis['t_step_s'] = float(ref.t_step)
    return params, analysis, ref


def run_name(sc, profile):
    """Return the run's folder name: the scenario's, with the profile if it runs several."""
    return sc.name if len(sc.profiles) == 1 else f'{sc.name}_{profile}'


def profile_checks(sc, profile):
    """Return the scenario's checks that apply to this profile, in its reading.

    A check with `profile` applies to that profile only. In `thesis` runs hysteresis is
    read the thesis's way (hysteresis_thesis_percent, docs/bags.md), and each thesis
    hysteresis figure of the scenario adds issue 18's goal: within a factor 1.5 of it
    (Fig. 60: within 1.5 percentage points). Beyond-the-thesis runs keep their own checks.
    """
    out = []
    for c in sc.checks:
        if c.get('profile', profile) != profile:
            continue
        c = {k: v for k, v in c.items() if k != 'profile'}
        if profile == 'thesis' and c['metric'] == 'hysteresis_percent':
            c['metric'] = 'hysteresis_thesis_percent'
        out.append(c)
    value = sc.thesis.get('hysteresis_percent')
    if profile == 'thesis' and value is not None and not sc.name.startswith('beyond_'):
        if sc.name.startswith('fig60_'):
            lo, hi, why = value - 1.5, value + 1.5, 'within 1.5 points'
        else:
            lo, hi, why = value / 1.5, value * 1.5, 'within x1.5'
        for kind, limit in (('min', lo), ('max', hi)):
            out.append({'metric': 'hysteresis_thesis_percent', kind: round(limit, 4),
                        'source': f'issue 18: thesis profile {why} of {value} %'})
    return out


def evaluate_checks(checks, report, sweep_top_hz=None):
    """Each scenario check against the report: name, limit, measured, passed, source.

    A chirp whose response never falls 3 dB below its low-frequency level within the
    sweep has no -3 dB frequency: its bandwidth is above the sweep's top frequency
    (`sweep_top_hz`), which is then reported as a lower bound (Section 4.4's reading:
    "at 100 Hz the magnitude is still higher than -3 dB").
    """
    out = []
    for c in checks:
        value = report.get(c['metric'])
        if isinstance(value, dict):
            value = value.get('mean')
        measured = float(value) if isinstance(value, (int, float)) else math.nan
        kind, limit = ('max', c['max']) if 'max' in c else ('min', c['min'])
        bound = ''
        if (c['metric'] == 'bandwidth_3db_hz' and not math.isfinite(measured)
                and sweep_top_hz and not report.get('problems')):
            measured, bound = float(sweep_top_hz), 'above the sweep: at least'
        passed = math.isfinite(measured) and (measured <= limit if kind == 'max'
                                              else measured >= limit)
        entry = {'metric': c['metric'], kind: limit, 'measured': measured,
                 'passed': bool(passed), 'source': c.get('source', '')}
        if bound:
            entry['bound'] = bound
        out.append(entry)
    return out


STALL_TIMEOUT_S = 120.0


def run(sc, out_dir, processes=False, timeout=None, on_progress=None, on_graph=None,
        profile=None, compensator=None):
    """Run one scenario; return its report dict (also written to <out_dir>/<name>/).

    ``profile`` (default: the scenario's first) names the controller profile, written as
    `profile` in the report; ``compensator`` (bouc_wen_* values) is the compensator's
    model where the scenario sets none (the campaign's identified set).

    on_graph(graph) is called once the graph is up and recorded, before the plant starts
    (fault injection, tools). A node process that dies raises graph.NodeDied after the
    bag is closed, with `bag` and `recorder` (its counters) filled in and
    <out_dir>/<name>/fault.json written.
    """
    from ..bag.report import analyze_bag
    from ..bag.recorder import BagRecorder, snapshot_parameters

    profile = profile or sc.profiles[0]
    params, analysis, ref = prepare(sc, profile, compensator)
    sc = scn.for_profile(sc, profile)
    run_dir = os.path.join(out_dir, run_name(sc, profile))
    bag_path = os.path.join(run_dir, 'bag')
    if os.path.lexists(bag_path):
        raise scn.ScenarioError(f'{bag_path} exists already; not overwriting it')
    os.makedirs(run_dir, exist_ok=True)
    steps = int(round(ref.duration * sc.control_rate_hz))
    dt_ns = int(round(1e9 / sc.control_rate_hz))
    # A stall limit, not a run time: a loop silent this long is stuck, while a loaded
    # host only makes a run slower (docs/faults.md, "Runner limits").
    timeout = timeout or STALL_TIMEOUT_S
    client = Client(f'experiment_{os.getpid()}')
    graph = Graph(params, processes=processes, log_dir=run_dir if processes else None)
    recorder = None
    collector = None
    died = None
    # The recorder gets a node, context and executor thread of its own: spun by the
    # runner's loop it would cost one wake-up of that loop per message (half the speed).
    rec = Client(f'recorder_{os.getpid()}')
    rec_thread = None
    t_wall = time.monotonic()
    try:
        graph.start()
        # Raw: the runner takes the bytes and only their stamp during the run (composed,
        # its thread shares the interpreter with the nodes'); deserialised when read.
        collector = Collector(client, '', ('measurement',), raw=True)
        client.wait_for_graph(graph, timeout=60.0)
        parameters = snapshot_parameters(client, [graph.fq(n) for n in graph.nodes])
        recorder = BagRecorder(rec.node, bag_path,
                               run_info={'scenario': sc.as_dict(), 'analysis': analysis,
                                         'processes': processes},
                               parameters=parameters)
        rec_thread = threading.Thread(target=_spin_quietly, args=(rec.executor,), daemon=True)
        rec_thread.start()
        if not client.spin_until(lambda: all(s.get_publisher_count() > 0
                                             for s in recorder._subs), 30.0):
            raise TimeoutError('the recorder did not meet the publishers within 30 s')
        if on_graph is not None:
            on_graph(graph)
        meas_topic = recorder.node.resolve_topic_name('measurement')
        run_lockstep(client, graph, steps * dt_ns, collector, timeout, on_progress,
                     behind=lambda plant_ns: plant_ns // dt_ns + 1 - min(
                         collector.steps_seen, recorder.received.get(meas_topic, 0)))
        # Let the last messages of the other topics (drive, analysis) reach the bag.
        client.spin_until(lambda: False, 0.5)
        _drain(client, recorder, collector)
        # Steps, not messages: a step the plant re-sent after a stall may reach one
        # listener twice and the other once (the bag's stamps are what count).
        lost = collector.steps_seen - recorder.received.get(meas_topic, 0)
        if lost > 0:
            # Figures read on a bag with holes would pass for the run's: refuse them.
            raise RuntimeError(f'the recorder missed {lost} of {collector.steps_seen} '
                               'measurements')
    except NodeDied as e:
        died = e
        raise
    finally:
        if recorder is not None:
            _drain(client, recorder, collector)
        # The recorder's readers go before the graph's participants do: Fast DDS 3.2
        # deadlocked once deleting a reader while it removed a departed participant's
        # writers (docs/testing.md, "Fresh-clone runs").
        if rec_thread is not None:
            rec.executor.shutdown(timeout_sec=5.0)
            rec_thread.join(5.0)
        if recorder is not None:
            recorder.close()
        rec.close()
        graph.stop()
        if recorder is not None and died is not None:
            died.bag, died.recorder = bag_path, recorder.status()
            _write_fault(run_dir, died)
        client.close()
    wall = time.monotonic() - t_wall
    report = analyze_bag(bag_path, run_dir)
    if sc.analysis.get('gauge'):
        report.update(gauge_figures(bag_path))
    if sc.analysis.get('model_error'):
        report['model_error_percent'] = model_error_percent(bag_path, compensator)
    report['scenario'] = run_name(sc, profile)
    report['reproduces'] = sc.reproduces
    report['thesis'] = sc.thesis
    report['profile'] = profile
    report['compensator'] = dict(compensator or {})
    top = max(ref.f0_hz, ref.f1_hz) if ref.kind == 'chirp' else None
    report['checks'] = evaluate_checks(profile_checks(sc, profile), report, top)
    report['wall_time_s'] = wall
    report['simulated_time_s'] = float(ref.duration)
    report['steps'] = steps
    report['processes'] = processes
    with open(os.path.join(run_dir, 'report.json'), 'w') as f:
        json.dump(report, f, indent=2, sort_keys=True, default=_json_default)
    return report


GAUGE_KEYS = {'hysteresis_percent': 'hysteresis_gauge_percent',
              'hysteresis_thesis_percent': 'hysteresis_gauge_thesis_percent'}


def gauge_figures(bag_path):
    """Return the bag's hysteresis read on the strain gauge (the signal the loop closes on).

    A scenario with `analysis: {gauge: true}` reports it beside the laser's figures: on the
    mounted flapper the laser sees the play between gauge and nozzle (docs/model.md
    section 9), which no compensator or loop on the gauge can reach (docs/campaign.md).
    """
    from ..bag.report import analyze_bag
    g = analyze_bag(bag_path, None, {'output_signal': 'strain_gauge'}, plots=False)
    return {new: g.get(old) for old, new in GAUGE_KEYS.items()}


def model_error_percent(bag_path, compensator=None):
    """Section 4.2's model-vs-measurement figure of an open-loop bare-APA bag (%).

    The compensator's Bouc-Wen model (``compensator``: bouc_wen_* values, the campaign's
    identified set; else the compensator node's default, Table 12) run forward on the
    recorded stack voltage from rest, against the laser: max |model - measured| per 80 um
    of full stroke, as Figs. 48-56 quote it.
    """
    from ..core import thesis
    from ..core.bouc_wen import BoucWen, BoucWenParams
    from .identify import load_run
    run = load_run(bag_path)
    values = {k[len('bouc_wen_'):]: float(v) for k, v in (compensator or {}).items()
              if k.startswith('bouc_wen_')}
    model = np.asarray(BoucWen(BoucWenParams(**values)).simulate(run.v))
    return float(100.0 * np.max(np.abs(model - run.y)) / thesis.MODEL_ERROR_STROKE_M)


def _drain(client, recorder, collector):
    # Everything the runner's own subscription got, the recorder's got too (both are
    # reliable, keep-all or deep): wait, bounded, until its count has caught up.
    if collector is None:
        return
    topic = recorder.node.resolve_topic_name('measurement')

    def caught_up():
        return recorder.status()['received'].get(topic, 0) >= len(
            collector.messages['measurement'])

    client.spin_until(caught_up, DRAIN_TIMEOUT_S)


def _write_fault(run_dir, died):
    fault = {'message': died.line(), 't_sim_s': died.t_sim_s, 'bag': died.bag,
             'recorder': died.recorder,
             'deaths': [{'node': d.name, 'pid': d.pid, 'returncode': d.returncode,
                         'signal': d.signal, 'last_line': d.last_line}
                        for d in died.deaths]}
    with open(os.path.join(run_dir, 'fault.json'), 'w') as f:
        json.dump(fault, f, indent=2, sort_keys=True)


def _spin_quietly(executor):
    try:
        executor.spin()
    except Exception:   # noqa: BLE001 - shutdown races end the thread quietly
        pass


def _json_default(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def summary_line(report):
    checks = report.get('checks', [])
    verdict = 'PASS' if all(c['passed'] for c in checks) else 'FAIL'
    parts = [f"{c['metric']} {c['measured']:.4g} ({'<=' if 'max' in c else '>='} "
             f"{c.get('max', c.get('min'))})" for c in checks]
    return (f"{report['scenario']}: {verdict} " + ', '.join(parts)
            + f" [{report['steps']} steps, {report['wall_time_s']:.1f} s wall]")


def scenario_file(arg):
    """Return the scenario path as given, else the installed scenarios/<arg>.yaml.

    A user outside the repository names a shipped scenario without knowing where the
    package's share/ is.
    """
    if os.path.exists(arg) or os.sep in arg:
        return arg
    from .. import config_path
    try:
        folder = config_path('scenarios')
    except FileNotFoundError as e:
        raise scn.ScenarioError(str(e)) from None
    name = arg[:-5] if arg.endswith('.yaml') else arg
    from ..inputs import check_name, InputError
    try:
        check_name(name, 'scenario name')
    except InputError as e:
        raise scn.ScenarioError(f'{arg}: no such file, and {e}') from None
    path = os.path.join(folder, name + '.yaml')
    if not os.path.isfile(path):
        raise scn.ScenarioError(f'{arg}: no such file, nor a scenario of that name in {folder}')
    return path
