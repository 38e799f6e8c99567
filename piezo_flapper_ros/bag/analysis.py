"""Offline analysis of a recorded run, with the figures the online analyzer publishes.

The bag is read once, message by message. Samples are made exactly as the
hysteresis_analyzer node makes them: `measurement`, the input (`reference`, `drive` or
the measured piezo voltage) and `reference` are paired by identical header stamps
(never by log time); time is t = stamp - t0, t0 = 0 in simulated time (the analyzer's
use_sim_time) else the first measurement stamp; only samples on the ``sample_rate_hz``
grid counted from t0 are used; a sample needs a finite input and an output and piezo
voltage within the analyzer's input guard (|y| <= 1 mm, |v| <= 1 kV); a reference
beyond 1 mm is refused as online. Which analysis applies comes from the reference kind:

- sine, triangle, ramp: per-cycle figures by core.metrics.CycleAnalyzer (the online
  code), memory one cycle; the report's means are over the inner cycles.
- step: core.metrics.step_info on the output against t_step.
- chirp: core.metrics.frequency_response from the input to the output, its -3 dB
  bandwidth, -90 degree crossing and resonance (coherence >= 0.9 bins inside the
  sweep's f0-f1 band, chirp_band).

Beyond the thesis (issue 10), and only when the bag has them: the plant's last
`diagnostics` status with a drive_mode (amplifier_mode auto or a rate-dependent plant)
gives the numbers handovers, handover_max_step_v, drive_f_hz, rate_f_eq_hz and
drive_mode_charge (1.0 when the last drive mode is charge, else 0.0); the last
`compensator_estimate` of an adaptive compensator gives estimate_A/B/C/d and
estimate_count (how many were published). They are top-level report keys, so a
scenario check can test them.

Step and chirp runs keep their grid samples (16 bytes each); the plots get at most a few
thousand decimated points per curve. Settings come from the bag's run_info (`analysis`,
then the parameter snapshot), else from the /parameter_events declarations, else from
the caller (CLI flags), else the analyzer's defaults; the report says which was used.
The analyzer's other refusal, a stamp more than 1 s ahead of its clock, depends on the
live clock and is not repeated here.
"""

from dataclasses import asdict
import math

import numpy as np

from ..core import thesis
from ..core.limits import MAX_DISPLACEMENT_M, MAX_VOLTAGE_V
from ..core.metrics import (bandwidth_3db_hz, CycleAnalyzer, frequency_response, inner_mean,
                            phase_crossing_hz, phase_deg, resonance_hz, spec_check, step_info)
from ..schema.run_time import RUN_TIME, run_origin_ns
from ..schema.topics import ANALYSIS_FIGURES, ESTIMATE_ENTRIES
from .pairing import Decimator, SamplePairer
from .reader import BagError, joint_state_entry, joint_state_stamp_ns, read_joint_state
from .recorder import jsonable
from .settings import (AnalysisError, chirp_band, CYCLE_KINDS, parameter_event_values,
                       resolve_settings)

JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'
# The figures of the online `analysis` topic.
ONLINE_FIGURES = ANALYSIS_FIGURES
# Issue 10 (beyond the thesis): the plant's last status keys, as numbers in the report,
# and the adaptive compensator's estimate names (bouc_wen_compensator's
# `compensator_estimate`).
PLANT_STATUS_NUMBERS = ('handovers', 'handover_max_step_v', 'drive_f_hz', 'rate_f_eq_hz')
ESTIMATE_NAMES = tuple(n.removeprefix('bouc_wen_') for n in ESTIMATE_ENTRIES)
MAX_LOOP_CYCLES = 10          # loops drawn (the first cycles)
LOOP_POINTS = 2000            # points per drawn loop
TIME_POINTS = 20000           # points per time-series curve


# ----------------------------------------------------------------------------- topics

def find_topics(topics, namespace=None):
    """Map the roles (measurement, reference, drive, analysis) to the bag's topic names.

    With ``namespace`` None a single ``*/measurement`` topic sets it; several (two
    actuators in one bag) need it given.
    """
    if namespace is None:
        cands = sorted(t for t in topics if t.rsplit('/', 1)[-1] == 'measurement')
        if not cands:
            raise AnalysisError('bag has no measurement topic (topics: '
                                + (', '.join(sorted(topics)) or 'none') + ')')
        if len(cands) > 1:
            raise AnalysisError('bag has several measurement topics (' + ', '.join(cands)
                                + '): give the namespace')
        namespace = cands[0].rsplit('/', 1)[0]
    namespace = namespace.rstrip('/')
    out = {}
    for role in ('measurement', 'reference', 'drive', 'analysis'):
        name = f'{namespace}/{role}'
        if name in topics:
            msgtype = topics[name][0]
            if msgtype != JOINT_STATE:
                raise AnalysisError(f'topic {name} has type {msgtype}, expected {JOINT_STATE}')
            out[role] = name
    if 'measurement' not in out:
        raise AnalysisError(f'bag has no topic {namespace}/measurement')
    return namespace, out


def find_status_topics(topics, namespace):
    """Map 'diagnostics' and 'estimate' to the bag's topics of the right type, if any.

    Neither is needed for the loop figures: a topic missing or of another type is left
    out, not an error.
    """
    out = {}
    for role, name, msgtype in (('diagnostics', 'diagnostics', DIAGNOSTIC_ARRAY),
                                ('estimate', 'compensator_estimate', JOINT_STATE)):
        topic = f'{namespace}/{name}'
        if topic in topics and topics[topic][0] == msgtype:
            out[role] = topic
    return out


# ------------------------------------------------------------------------------ analysis

class _Run:
    """State of one streaming pass."""

    def __init__(self, settings):
        self.s = settings
        self.t0_ns = None
        self.n_samples = 0
        self.times = Decimator(TIME_POINTS)
        self.cycles = None
        self.loops = {}
        self.loop_stride = 1
        self.loop_seen = {}
        self.t_ns = []
        self.t = []
        self.x = []
        self.y = []
        self.reference_unit = None
        if settings.kind in CYCLE_KINDS:
            self.cycles = CycleAnalyzer(settings.period_s)
            fs = settings.sample_rate_hz or 0.0
            per_cycle = settings.period_s * fs if fs > 0.0 else None
            if per_cycle:
                self.loop_stride = max(1, int(math.ceil(per_cycle / LOOP_POINTS)))

    def sample(self, t_ns, x, y, r):
        # Waveform time: the reference generator's start_s after the run's first sample.
        t = (t_ns - self.t0_ns) * 1e-9 - self.s.start_s
        self.n_samples += 1
        self.times.add((t, x, y, r))
        if self.cycles is not None:
            self.cycles.add(t, x, y, r if math.isfinite(r) else None)
            k = math.floor(t / self.s.period_s)
            if 0 <= k < MAX_LOOP_CYCLES:
                seen = self.loop_seen.get(k, 0)
                if seen % self.loop_stride == 0:
                    self.loops.setdefault(k, []).append((x, y))
                self.loop_seen[k] = seen + 1
        else:
            self.t_ns.append(t_ns)
            self.t.append(t)
            self.x.append(x)
            self.y.append(y)


class _Status:
    """The plant's last issue-10 status and the compensator's last estimate.

    Diagnostics come seldom (every diagnostics_period_s of plant time, and at each
    hand-over): the raw messages are kept and only decoded, latest first, at the end.
    """

    def __init__(self, bag, topics, namespace):
        self.bag = bag
        self.topics = topics
        self.plant = f'{namespace}/plant_simulator'
        self.diagnostics = []
        self.estimate = None
        self.estimates = 0

    def add(self, role, msgtype, raw):
        if role == 'diagnostics':
            self.diagnostics.append((msgtype, raw))
            return
        _, names, position, _ = _decode(self.bag, msgtype, raw)
        self.estimate = {k: joint_state_entry(names, position, f'bouc_wen_{k}')
                         for k in ESTIMATE_NAMES}
        self.estimates += 1

    def plant_status(self):
        """Return {key: value string} of the plant's last status message, or None."""
        for msgtype, raw in reversed(self.diagnostics):
            msg = self.bag.deserialize(raw, msgtype)
            for st in msg.status:
                if st.name == self.plant:
                    return {kv.key: kv.value for kv in st.values}
        return None

    def report(self):
        """Report keys: the plant's drive figures (auto / rate-dependent) and estimate."""
        out = {}
        plant = self.plant_status()
        if plant is not None and 'drive_mode' in plant:
            out['drive_mode'] = plant['drive_mode']
            out['drive_mode_charge'] = 1.0 if plant['drive_mode'] == 'charge' else 0.0
            for key in PLANT_STATUS_NUMBERS:
                out[key] = _float(plant.get(key))
        if self.estimate is not None:
            for k in ESTIMATE_NAMES:
                out[f'estimate_{k}'] = self.estimate[k]
            out['estimate_count'] = self.estimates
        return out


def _float(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def _stream(bag, roles, settings, run, online, pairer, status=None):
    wanted = {roles[k]: k for k in roles}
    if status is not None:
        wanted.update({t: role for role, t in status.topics.items()})
    grid = settings.grid_ns
    stamp = joint_state_stamp_ns
    early = []      # input messages logged before the first measurement
    for topic, msgtype, _, raw in bag.messages(list(wanted)):
        role = wanted[topic]
        try:
            if role == 'analysis':
                d = _decode(bag, msgtype, raw)
                online.append(dict(zip(d[1], d[2])))
                continue
            if role in ('diagnostics', 'estimate'):
                status.add(role, msgtype, raw)
                continue
            t_ns = stamp(raw)
            if run.t0_ns is None:
                if role != 'measurement':
                    early.append((role, t_ns, msgtype, raw))
                    continue
                # As online: simulated time counts from 0, wall time from the run's first
                # sample (its run_time entry; else this sample).
                run.t0_ns = _run_origin_ns(bag, msgtype, raw, t_ns, settings.sim_time)
                for item in early:
                    if not (grid and (item[1] - run.t0_ns) % grid):
                        _feed(bag, settings, run, pairer, *item)
                early = None
            if grid and (t_ns - run.t0_ns) % grid:
                continue
            _feed(bag, settings, run, pairer, role, t_ns, msgtype, raw)
        except (IndexError, ValueError, UnicodeDecodeError) as e:   # struct.error: ValueError
            raise BagError(f'{bag.path}: malformed {msgtype} message on {topic}: {e}') from None
    pairer.finish()


def _run_origin_ns(bag, msgtype, raw, t_ns, sim_time):
    if sim_time:
        return 0
    _, names, position, _ = _decode(bag, msgtype, raw)
    return run_origin_ns(t_ns, joint_state_entry(names, position, RUN_TIME))


def _decode(bag, msgtype, raw):
    return read_joint_state(bag, raw, msgtype)


def _feed(bag, settings, run, pairer, role, t_ns, msgtype, raw):
    _, names, position, effort = _decode(bag, msgtype, raw)
    if role == 'measurement':
        out = settings.output_signal
        y = joint_state_entry(names, position, out)
        v = joint_state_entry(names, effort, out)
        # The analyzer's input guard: a sample needs a sane output and piezo voltage.
        if abs(y) <= MAX_DISPLACEMENT_M and abs(v) <= MAX_VOLTAGE_V:
            pairer.measurement(t_ns, y, v)
        else:
            pairer.refused += 1
    elif role == 'reference':
        pos = joint_state_entry(names, position, 'reference')
        eff = joint_state_entry(names, effort, 'reference')
        if abs(pos) > MAX_DISPLACEMENT_M:
            pairer.refused += 1
            return
        if run.reference_unit is None and (math.isfinite(pos) or math.isfinite(eff)):
            run.reference_unit = 'm' if math.isfinite(pos) else 'V'
        pairer.reference(t_ns, pos, eff)
    else:
        pairer.drive(t_ns, joint_state_entry(names, effort, 'drive'))


def _figure(values):
    v = [float(x) for x in values]
    finite = [x for x in v if math.isfinite(x)]
    return {'mean': inner_mean(v) if v else None, 'max': max(finite) if finite else None,
            'per_cycle': v}


def _compare_online(online, results):
    """How the offline per-cycle figures compare with the online `analysis` messages.

    Only the cycles both have are compared: a bag that joined mid-run holds the online
    figures of a cycle it has only part of the samples of (issue 21: that read as
    "DIFFERS" with a difference of 0). ``online_only`` lists those cycles; ``agrees``
    needs at least one compared cycle, each within 1e-9.
    """
    by_index = {r.index: r for r in results}
    worst = 0.0
    agrees = True
    rows = []
    compared = 0
    online_only = []
    for msg in online:
        rows.append({k: msg.get(k) for k in ONLINE_FIGURES})
        index = int(msg.get('cycle', -1))
        r = by_index.get(index)
        if r is None:
            online_only.append(index)
            continue
        compared += 1
        for key in ONLINE_FIGURES[1:]:
            if key not in msg:
                continue    # a bag from before the figure was published
            a, b = float(msg.get(key, math.nan)), float(getattr(r, key))
            if math.isnan(a) and math.isnan(b):
                continue
            diff = abs(a - b) / max(abs(a), abs(b), 1e-300)
            worst = max(worst, diff)
            if not diff <= 1e-9:
                agrees = False
    return {'cycles': len(online), 'compared': compared, 'online_only': online_only,
            'agrees': agrees and compared > 0, 'max_relative_difference': worst,
            'per_cycle': rows}


def _spec_rows(kind, report):
    rows = []
    if kind in CYCLE_KINDS:
        rows.append(spec_check('hysteresis_percent (Table 5: < 3 %)',
                               _num(report['hysteresis_percent']['mean']),
                               thesis.SPEC_HYSTERESIS_PERCENT))
        rows.append(spec_check('peak_to_peak_m (Table 5: stroke within +-15 um)',
                               _num(report['peak_to_peak_m']['max']),
                               2.0 * thesis.SPEC_STROKE_M))
    elif kind == 'step':
        for name, limit, label in (
                ('rise_time_s', thesis.SPEC_RISE_TIME_S, 'Table 7: < 2 ms'),
                ('settling_time_s', thesis.SPEC_SETTLING_TIME_S, 'Table 7: < 5 ms at 1 %'),
                ('overshoot_percent', thesis.SPEC_OVERSHOOT_PERCENT, 'Table 7: < 10 %'),
                ('undershoot_percent', thesis.SPEC_UNDERSHOOT_PERCENT, 'Table 7: < 1 %')):
            rows.append(spec_check(f'{name} ({label})', _num(report[name]), limit))
    else:
        rows.append(spec_check('bandwidth_3db_hz (Table 7: > 150 Hz at -3 dB)',
                               _num(report['bandwidth_3db_hz']), thesis.SPEC_BANDWIDTH_HZ,
                               'min'))
        rows.append(spec_check('phase_90_hz (Table 7: > 150 Hz at 90 deg)',
                               _num(report['phase_90_hz']), thesis.SPEC_BANDWIDTH_HZ, 'min'))
        rows.append(spec_check('resonance_hz (Table 5: > 500 Hz)',
                               _num(report['resonance_hz']), thesis.SPEC_RESONANCE_HZ, 'min'))
    return rows


def _num(v):
    return math.nan if v is None else float(v)


def empty_report():
    """Every report.json key, with null for what an analysis does not measure.

    The issue-10 keys (module docstring) are not here: a report has them only when the
    bag does.
    """
    none = {'mean': None, 'max': None, 'per_cycle': []}
    return {'kind': None, 'hysteresis_percent': dict(none),
            'hysteresis_input_axis_percent': dict(none),
            'hysteresis_thesis_percent': dict(none), 'max_tracking_error_m': dict(none),
            'rms_tracking_error_m': dict(none), 'peak_to_peak_m': dict(none),
            'rise_time_s': None, 'settling_time_s': None, 'overshoot_percent': None,
            'undershoot_percent': None, 'bandwidth_3db_hz': None, 'phase_90_hz': None,
            'resonance_hz': None, 'resonance_peak_db': None, 'spec': [], 'settings': {},
            'samples': 0, 'online_analysis': None, 'parameter_changes': [], 'problems': [],
            'bag': {}, 'run_info': {}, 'plots': []}


def analyze(bag, overrides=None):
    """Analyse an open Bag; return (report dict, plot data dict)."""
    overrides = dict(overrides or {})
    run_info = bag.run_info()
    namespace, roles = find_topics(bag.topics, overrides.pop('namespace', None))
    events, changes = parameter_event_values(bag)
    settings = resolve_settings(run_info, events, overrides, namespace)
    if settings.input_signal == 'reference' and 'reference' not in roles:
        raise AnalysisError(f'bag has no topic {namespace}/reference (the input signal)')
    if settings.input_signal == 'drive' and 'drive' not in roles:
        raise AnalysisError(f'bag has no topic {namespace}/drive (the input signal)')
    stream_roles = {k: v for k, v in roles.items()
                    if k != 'drive' or settings.input_signal == 'drive'}

    run = _Run(settings)
    online = []
    pairer = SamplePairer(settings.input_signal, run.sample,
                          has_reference='reference' in stream_roles,
                          has_drive='drive' in stream_roles)
    status = _Status(bag, find_status_topics(bag.topics, namespace), namespace)
    _stream(bag, stream_roles, settings, run, online, pairer, status)
    if run.n_samples == 0:
        raise AnalysisError(f'no {settings.output_signal} samples paired with the '
                            f'{settings.input_signal} in the bag')

    report = empty_report()
    report['kind'] = settings.kind
    report['samples'] = run.n_samples
    report['settings'] = asdict(settings)
    report['parameter_changes'] = changes
    report['run_info'] = run_info
    report['bag'] = {'path': str(bag.path), 'complete': bag.complete, 'note': bag.note,
                     'topics': {t: n for t, (_, n) in sorted(bag.topics.items())},
                     'duplicate_stamps': pairer.duplicates, 'unpaired': pairer.unpaired,
                     'refused': pairer.refused}
    unit = run.reference_unit or settings.unit
    data = {'settings': settings, 'unit': unit, 'times': run.times.array(4)}

    if settings.kind in CYCLE_KINDS:
        if settings.close_last_cycle:
            run.cycles.finish()
        results = run.cycles.results
        report['hysteresis_percent'] = _figure(r.hysteresis_percent for r in results)
        report['hysteresis_input_axis_percent'] = _figure(
            r.hysteresis_input_axis_percent for r in results)
        report['hysteresis_thesis_percent'] = _figure(
            r.hysteresis_thesis_percent for r in results)
        report['max_tracking_error_m'] = _figure(r.max_tracking_error for r in results)
        report['rms_tracking_error_m'] = _figure(r.rms_tracking_error for r in results)
        report['peak_to_peak_m'] = _figure(r.peak_to_peak for r in results)
        report['cycles'] = [{'index': r.index, 't_start_s': r.t_start, 't_end_s': r.t_end,
                             'samples': r.n_samples} for r in results]
        if online:
            report['online_analysis'] = _compare_online(online, results)
        if not results:
            report['problems'].append('no complete cycle in the bag')
        data['loops'] = {k: np.asarray(v) for k, v in sorted(run.loops.items())}
        data['cycles_total'] = len(results)
    elif settings.kind == 'step':
        t, y = np.asarray(run.t), np.asarray(run.y)
        try:
            info = step_info(t, y, settings.t_step_s, band=thesis.SPEC_SETTLING_BAND)
        except ValueError as e:
            info = None
            report['problems'].append(f'step_info: {e}')
        if info is not None:
            for k in ('rise_time_s', 'settling_time_s', 'overshoot_percent',
                      'undershoot_percent'):
                report[k] = info[k]
            report['step'] = info
        data['step'] = {'t': t, 'y': y, 'info': info, 't_step': settings.t_step_s}
    else:
        t, x, y = np.asarray(run.t), np.asarray(run.x), np.asarray(run.y)
        fs = settings.sample_rate_hz
        if not fs > 0.0 and t.size > 1:
            # Every step: the rate from the integer stamps, exact for a fixed step.
            fs = 1e9 / float(np.median(np.diff(np.asarray(run.t_ns))))
        if t.size < 16:
            report['problems'].append(f'chirp: only {t.size} samples')
        else:
            f, h, coh = frequency_response(x, y, fs)
            band = chirp_band(settings, f[1] - f[0]) if f.size > 1 else None
            coherent = (coh >= 0.9) & (f > 0.0)
            below = coherent if band is None else coherent & (f <= band[1])
            used = below if band is None else below & (f >= band[0])
            # -3 dB and -90 deg: from the lowest coherent bin, as before (the reference
            # level), up to the sweep's top. The resonance, a peak among its neighbours,
            # only inside the band: the edge bins made the spurious one.
            fs_, hs_ = f[below], h[below]
            report['bandwidth_3db_hz'] = bandwidth_3db_hz(fs_, hs_)
            report['phase_90_hz'] = phase_crossing_hz(fs_, hs_, -90.0)
            fb, hb = f[used], h[used]
            report['resonance_hz'], report['resonance_peak_db'] = resonance_hz(fb, hb)
            report['chirp'] = {'band_hz': None if band is None else list(band),
                               'bins_used': int(used.sum()), 'bins': int(f.size),
                               'note': None}
            top = float(fb[-1]) if fb.size else math.nan
            if not math.isfinite(report['resonance_hz']) \
                    and not top > thesis.SPEC_RESONANCE_HZ:
                # Not a problem of the run (experiment.evaluate_checks reads `problems`):
                # the sweep is too low to show it.
                report['chirp']['note'] = (
                    f'no resonance up to {top:.4g} Hz, the highest bin used: Table 5 '
                    f'asks > {thesis.SPEC_RESONANCE_HZ:g} Hz, beyond this sweep (not '
                    'measured = failed)')
            # Unwrapped over the bins used only, as phase_crossing_hz does.
            phase = np.full(f.size, math.nan)
            if fb.size:
                phase[used] = phase_deg(hb)
            data['bode'] = {'f': f, 'H': h, 'coherence': coh, 'used': used,
                            'phase_deg': phase}
    report['spec'] = _spec_rows(settings.kind, report)
    # Only runs that have them get these keys: every other report stays as it was.
    report.update(status.report())
    return jsonable(report), data
