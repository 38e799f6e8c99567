"""Identification from recorded bags: the Bouc-Wen stack and the linear dynamics.

The identify tool (cli/identify.py) is its command line; tune reads and writes the same
parameter files.
"""

import math
from pathlib import Path

import numpy as np

from ..core import identification as ident
from ..core.dynamics_fit import fit_dynamics
from ..core.plant import PlantParams
from ..schema import params_file
from ..schema.params_file import node_key

SENSORS = ('laser', 'strain_gauge')
DYNAMIC_KINDS = ('chirp', 'step')
# The model must reproduce a held-out run to this fraction of its full stroke (issue 7).
VALIDATION_LIMIT_PERCENT = 1.0


class IdentifyError(ValueError):
    """Input that cannot be identified from, with a one-line reason."""


# ------------------------------------------------------------------- bags to runs

def _topic(bag, name, namespace):
    wanted = f'{namespace.rstrip("/")}/{name}' if namespace else None

    def matches(t):
        if wanted:
            return t == wanted
        return t.lstrip('/') == name or t.endswith('/' + name)

    found = [t for t in bag.topics if matches(t)]
    if not found:
        return None
    if len(found) > 1:
        raise IdentifyError(f'{bag.path}: several {name} topics ({", ".join(found)}); '
                            'choose one with --namespace')
    msgtype = bag.topics[found[0]][0]
    if msgtype != 'sensor_msgs/msg/JointState':
        # Of another type its messages cannot be read as samples (issue 22: a traceback).
        raise IdentifyError(f'{bag.path}: {found[0]} is {msgtype}, expected '
                            'sensor_msgs/msg/JointState')
    return found[0]


def _joint_states(bag, topic):
    """{stamp ns: (names, position, effort)} of a JointState topic, first copy per stamp."""
    from ..bag.reader import read_joint_state
    out = {}
    for _, msgtype, _, raw in bag.messages([topic]):
        m = read_joint_state(bag, raw, msgtype)
        out.setdefault(m[0], m[1:])
    return out


def _run_context(bag):
    """Return (reference kind, frequency Hz, plant parameters) from the run_info."""
    info = bag.run_info()
    scenario = info.get('scenario') or {}
    ref = (scenario.get('nodes') or {}).get('reference_generator') or {}
    kind = str(ref.get('kind', '') or (info.get('analysis') or {}).get('reference_kind', ''))
    freq = ref.get('frequency_hz')
    plant = {}
    for node, values in (info.get('parameters') or {}).items():
        if node.rstrip('/').endswith('plant_simulator') and isinstance(values, dict):
            plant = values
    return kind, float(freq) if isinstance(freq, (int, float)) else math.nan, plant


def load_run(path, sensor='laser', sensor_rate_hz=None, namespace='', label=None):
    """Read one bag into an identification Run (piezo voltage and one sensor, SI).

    The voltage is the measurement's effort (the piezo voltage the plant reports); a bag
    without it falls back on `drive`, the command of the step before (the plant holds it
    over the step). ``sensor_rate_hz`` keeps only the instants a sample-and-hold sensor
    took a new value (default: the recorded plant_simulator `<sensor>_rate_hz`, 0 = every
    sample).
    """
    from ..bag.reader import BagError, joint_state_entry, open_bag
    if sensor not in SENSORS:
        raise IdentifyError(f'sensor must be one of {", ".join(SENSORS)}')
    try:
        with open_bag(path) as bag:
            topic = _topic(bag, 'measurement', namespace)
            if topic is None:
                raise IdentifyError(f'{path}: no measurement topic')
            meas = _joint_states(bag, topic)
            drive_topic = _topic(bag, 'drive', namespace)
            drive = _joint_states(bag, drive_topic) if drive_topic else {}
            kind, freq, plant = _run_context(bag)
    except BagError as e:
        raise IdentifyError(str(e)) from None
    if not meas:
        raise IdentifyError(f'{path}: the measurement topic is empty')
    stamps = np.array(sorted(meas), dtype=np.int64)
    y = np.array([joint_state_entry(meas[s][0], meas[s][1], sensor) for s in stamps])
    v = np.array([joint_state_entry(meas[s][0], meas[s][2], sensor) for s in stamps])
    if not np.any(np.isfinite(v)):
        if not drive:
            raise IdentifyError(f'{path}: no piezo voltage (measurement effort) and no drive')
        cmd = {s: joint_state_entry(m[0], m[2], 'drive') for s, m in drive.items()}
        prev = np.concatenate(([stamps[0]], stamps[:-1]))
        v = np.array([cmd.get(int(s), math.nan) for s in prev])
    if not np.any(np.isfinite(y)):
        raise IdentifyError(f'{path}: no {sensor} readings in the measurement topic')
    t = (stamps - stamps[0]) * 1e-9
    if sensor_rate_hz is None:
        sensor_rate_hz = float(plant.get(f'{sensor}_rate_hz', 0.0) or 0.0)
    keep = ident.sensor_instants(t, sensor_rate_hz)
    name = label or Path(path).name
    try:
        return ident.Run(t[keep], v[keep], y[keep], label=name, kind=kind, frequency_hz=freq)
    except ValueError as e:
        raise IdentifyError(f'{path}: {e}') from None


# ------------------------------------------------------------- parameter files

def parameter_data(fit, dynamics=None, lever=None, namespace=''):
    """Return the parameter file as a dict: the plant and (if invertible) compensator.

    The plant gets the stack's own d and A (the fit's, i.e. measured over stroke_gain) and
    coupling = stroke_gain / lever, so its coupling × lever is the stroke gain the fit
    assumed; mode_hz and damping_ratio when a dynamics run was fitted. Keys are
    node_key(<node>, namespace).
    """
    p = fit.params
    lever = PlantParams().lever if lever is None else float(lever)
    bw = {'bouc_wen_A': float(p.A), 'bouc_wen_B': float(p.B), 'bouc_wen_C': float(p.C),
          'bouc_wen_d': float(p.d), 'bouc_wen_n': float(p.n)}
    plant = dict(bw, coupling=float(fit.stroke_gain / lever), lever=lever)
    if dynamics is not None:
        plant['mode_hz'] = float(dynamics.mode_hz)
        plant['damping_ratio'] = float(dynamics.damping_ratio)
    out = {node_key('plant_simulator', namespace): {'ros__parameters': plant}}
    if fit.invertibility_margin > 0.0:
        out[node_key('bouc_wen_compensator', namespace)] = {
            'ros__parameters': dict(bw, stroke_gain=float(fit.stroke_gain))}
    return out


def read_parameter_file(path):
    """Return {node name: {parameter: value}} of a parameter file (schema/params_file.py).

    Values typed as rcl types them (`bouc_wen_A: 2e-7` is a double); IdentifyError (one
    line) for a file rcl would refuse.
    """
    try:
        return params_file.node_values(path)
    except params_file.ParamsFileError as e:
        raise IdentifyError(str(e)) from None


# ------------------------------------------------------------------------ report

def _um(x):
    return f'{x / ident.UM:.6g}'


def report_lines(report):
    """Human-readable lines of an identification report dict."""
    f = report['fit']
    se = f['stderr']
    rel = f['relative_stderr_percent']
    lines = [f"Bouc-Wen fit of {len(f['runs'])} run(s), {f['samples']} samples, "
             f"{f['evaluations']} model evaluations, {f['seconds']:.2f} s",
             f"  d = {_um(f['d'])} um/V (+- {_um(se['d'])}, {rel['d']:.2g} %)",
             f"  A = {_um(f['A'])} um/V (+- {_um(se['A'])}, {rel['A']:.2g} %)",
             f"  B = {f['B']:.6g} (+- {se['B']:.2g}, {rel['B']:.2g} %)",
             f"  C = {f['C']:.6g} (+- {se['C']:.2g}, {rel['C']:.2g} %)",
             f"  n = {f['n']:.6g}" + (f" (+- {se['n']:.2g})" if 'n' in se else ' (fixed)'),
             f"  delay = {f['delay_s'] * 1e6:.4g} us (of the displacement after the voltage; "
             'negative: it leads)',
             f"  stroke gain (nozzle m per free-stroke m) = {f['stroke_gain']:.6g}, assumed",
             f"  residual: rms {f['rms_percent_of_stroke']:.3g} %, max "
             f"{f['max_percent_of_stroke']:.3g} % of full stroke (thesis: ~2 %, Sec. 3.4.5)",
             f"  invertibility margin d - 2AB/(B+C) = {_um(f['invertibility_margin_m_per_v'])}"
             f" um/V: " + ('compensator can invert it' if f['invertible'] else
                           'NOT invertible, the compensator would refuse it')]
    for q in f['per_run']:
        lines.append(f"    {q['label']}: rms {q['rms_percent']:.3g} %, max "
                     f"{q['max_percent']:.3g} % of {q['stroke_m'] * 1e6:.4g} um")
    for q in report.get('validation', []):
        verdict = 'ok' if q['passed'] else 'FAILED'
        lines.append(f"  held out {q['label']} ({q['frequency_hz']:.4g} Hz): rms "
                     f"{q['rms_percent']:.3g} %, max {q['max_percent']:.3g} % of stroke "
                     f"(limit {VALIDATION_LIMIT_PERCENT} %): {verdict}")
    dyn = report.get('dynamics')
    if dyn:
        lines.append(f"Dynamics from {dyn['run']}: mode {dyn['mode_hz']:.5g} Hz "
                     f"(+- {dyn['stderr']['mode_hz']:.2g}), damping ratio "
                     f"{dyn['damping_ratio']:.4g} (+- {dyn['stderr']['damping_ratio']:.2g}), "
                     f"static gain {dyn['static_gain']:.5g} {dyn['static_gain_unit']}, "
                     f"residual {dyn['rms_percent_of_stroke']:.3g} % of stroke")
    drift = report.get('drift')
    if drift:
        lines.append('Per-frequency fits (Table 15 style):')
        head = '  ' + ' '.join(f'{lab:>14}' for lab in drift['labels'])
        lines.append('  f (Hz)       ' + ' '.join(f'{q:>14.4g}' for q in drift['frequencies_hz']))
        lines.append('  param' + head[5:])
        for k, e in drift['parameters'].items():
            unit = 1.0 / ident.UM if k in ('d', 'A') else 1.0
            vals = ' '.join(f'{q * unit:>14.5g}' for q in e['values'])
            slope = e.get('slope_per_decade')
            tail = (f"  spread {e['spread_percent']:.3g} %"
                    + (f", {slope * unit:+.3g}/decade" if slope is not None else '')
                    + (' (beyond noise)' if e['significant'] else ' (within noise)'))
            lines.append(f'  {k:<12} {vals}{tail}')
    return lines


def json_safe(value):
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -------------------------------------------------------------------------- main

def identify(hysteresis_runs, dynamics_runs=(), validation_runs=(), stroke_gain=None,
             fit_n=False, per_frequency=False):
    """Fit everything the CLI fits.

    Returns (report dict, BoucWenFit, DynamicsFit or None, [(run, BoucWenFit)] per run).
    """
    g = PlantParams().stroke_gain if stroke_gain is None else float(stroke_gain)
    if not hysteresis_runs:
        raise IdentifyError('no open-loop hysteresis run to fit the Bouc-Wen model to')
    fit = ident.fit_bouc_wen(hysteresis_runs, g, fit_n=fit_n)
    report = {'fit': fit.summary(), 'validation': []}
    for run in validation_runs:
        q = ident.simulation_error(fit.params, run, g, delay_s=fit.delay_s)
        q['passed'] = q['max_percent'] < VALIDATION_LIMIT_PERCENT
        report['validation'].append(q)
    dyn = None
    if dynamics_runs:
        dyn = fit_dynamics(dynamics_runs[0], fit.params, g)
        report['dynamics'] = dyn.summary()
        report['dynamics']['linear_static_gain_m_per_v'] = fit_dynamics(
            dynamics_runs[0]).gain
    per = []
    if per_frequency:
        fits = ident.fit_per_run(hysteresis_runs, g, fit_n=fit_n)
        per = list(zip(hysteresis_runs, fits))
        report['per_frequency'] = [f.summary() for f in fits]
        report['drift'] = ident.drift_report(fits, hysteresis_runs, pooled=fit)
    return report, fit, dyn, per


def parameter_comment(fit, dyn, sources):
    f = fit
    lines = ['Identified by piezo_flapper_ros identify from: ' + ', '.join(sources),
             f'Bouc-Wen residual rms {f.rms_percent:.3g} %, max {f.max_percent:.3g} % of '
             'full stroke; invertibility margin d - 2AB/(B+C) = '
             f'{f.invertibility_margin / ident.UM:.4g} um/V',
             f'Stroke gain (nozzle per free stroke) assumed: {f.stroke_gain:.6g}']
    if dyn is not None:
        lines.append(f'Mode {dyn.mode_hz:.5g} Hz, damping ratio {dyn.damping_ratio:.4g} '
                     f'from {dyn.label}')
    if f.invertibility_margin <= 0.0:
        lines.append('Not invertible (d <= 2AB/(B+C)): no bouc_wen_compensator section.')
    return '\n'.join(lines)


def per_frequency_path(out, run, index):
    tag = ''.join(ch if ch.isalnum() or ch in '._-' else '_' for ch in run.label)
    return out.with_name(f'{out.stem}_{index}_{tag}{out.suffix or ".yaml"}')
