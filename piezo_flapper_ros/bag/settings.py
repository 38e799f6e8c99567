"""What an offline analysis analyses and how: Settings, resolved from what the bag holds.

Settings come from the caller (CLI flags), then the bag's run_info (`analysis`, then the
parameter snapshot), then the /parameter_events declarations, else the analyzer's
defaults; Settings.sources says which was used. No rclpy here.
"""

from dataclasses import dataclass, field
import math

from ..schema.hysteresis_analyzer import SPECS as ANALYZER_SPECS
from .recorder import jsonable

CYCLE_KINDS = ('sine', 'triangle', 'ramp')
KINDS = CYCLE_KINDS + ('step', 'chirp')
INPUTS = ('reference', 'drive', 'piezo_voltage')
OUTPUTS = ('laser', 'strain_gauge')
# The hysteresis_analyzer node's defaults (schema/hysteresis_analyzer.py).
_ONLINE = {p.name: p.default for p in ANALYZER_SPECS}
DEFAULT_INPUT = _ONLINE['input_signal']
DEFAULT_OUTPUT = _ONLINE['output_signal']
DEFAULT_SAMPLE_RATE_HZ = _ONLINE['sample_rate_hz']


class AnalysisError(Exception):
    """A bag that holds a run but not what the analysis needs (one-line message)."""


@dataclass
class Settings:
    """What to analyse and how; ``sources`` tells where each value came from."""

    kind: str
    period_s: float = None
    input_signal: str = DEFAULT_INPUT
    output_signal: str = DEFAULT_OUTPUT
    sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ
    t_step_s: float = 0.0
    start_s: float = 0.0
    unit: str = 'm'
    namespace: str = ''
    sim_time: bool = False
    close_last_cycle: bool = False
    f0_hz: float = None
    f1_hz: float = None
    sources: dict = field(default_factory=dict)

    @property
    def grid_ns(self):
        return int(round(1e9 / self.sample_rate_hz)) if self.sample_rate_hz > 0.0 else 0


def _derived_period(ref):
    kind = ref.get('kind')
    if kind in ('sine', 'triangle') and ref.get('frequency_hz'):
        return 1.0 / float(ref['frequency_hz'])
    if kind == 'ramp' and ref.get('leg_s'):
        return 2.0 * float(ref['leg_s'])
    return None


def resolve_settings(run_info, events=None, overrides=None, namespace=''):
    """Resolve the Settings from overrides, run_info, the parameter snapshot, events.

    ``events``: {node: {name: value}} from /parameter_events (parameter_event_values);
    ``overrides``: keys of Settings given by the caller (None values ignored).
    Raises AnalysisError when the kind of reference cannot be found anywhere.
    """
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    analysis = dict(run_info.get('analysis') or {})
    snapshot = run_info.get('parameters') or {}
    events = events or {}
    ns = overrides.get('namespace', analysis.get('namespace', namespace)) or ''
    layers = [('override', overrides), ('run_info.analysis', analysis)]
    node_layers = []
    for label, store in (('run_info.parameters', snapshot), ('parameter_events', events)):
        node_layers.append((label, store.get(f'{ns}/hysteresis_analyzer') or {},
                            store.get(f'{ns}/reference_generator') or {}))

    sources = {}

    def pick(key, analyzer_key=None, reference_key=None, default=None):
        for label, layer in layers:
            if layer.get(key) is not None:
                sources[key] = label
                return layer[key]
        for label, ana, ref in node_layers:
            if analyzer_key and ana.get(analyzer_key) is not None:
                sources[key] = f'{label} {ns}/hysteresis_analyzer'
                return ana[analyzer_key]
            if reference_key and ref.get(reference_key) is not None:
                sources[key] = f'{label} {ns}/reference_generator'
                return ref[reference_key]
        sources[key] = 'default'
        return default

    kind = pick('kind', reference_key='kind')
    if kind is None:
        raise AnalysisError('cannot tell which analysis applies: the bag has no run_info '
                            'analysis settings, no reference_generator parameters and no '
                            'parameter events (give --kind)')
    if kind not in KINDS:
        raise AnalysisError(f'unknown reference kind {kind!r} (one of {", ".join(KINDS)})')
    period = pick('period_s', analyzer_key='period_s')
    if period is None:
        for label, _, ref in node_layers:
            period = _derived_period(ref)
            if period is not None:
                sources['period_s'] = f'{label} {ns}/reference_generator'
                break
    s = Settings(
        kind=kind, period_s=None if period is None else float(period),
        input_signal=pick('input_signal', 'input_signal', default=DEFAULT_INPUT),
        output_signal=pick('output_signal', 'output_signal', default=DEFAULT_OUTPUT),
        sample_rate_hz=float(pick('sample_rate_hz', 'sample_rate_hz',
                                  default=DEFAULT_SAMPLE_RATE_HZ)),
        t_step_s=float(pick('t_step_s', reference_key='t_step', default=0.0)),
        start_s=float(pick('start_s', 'start_s', 'start_s', default=0.0)),
        unit=pick('unit', reference_key='unit', default='m'),
        sim_time=bool(pick('sim_time', 'use_sim_time', default=False)),
        namespace=ns, close_last_cycle=bool(overrides.get('close_last_cycle', False)),
        f0_hz=_opt_float(pick('f0_hz', reference_key='f0_hz')) if kind == 'chirp' else None,
        f1_hz=_opt_float(pick('f1_hz', reference_key='f1_hz')) if kind == 'chirp' else None,
        sources=sources)
    if s.input_signal not in INPUTS:
        raise AnalysisError(f'input_signal {s.input_signal!r} is not one of {", ".join(INPUTS)}')
    if s.output_signal not in OUTPUTS:
        raise AnalysisError(f'output_signal {s.output_signal!r} is not one of '
                            f'{", ".join(OUTPUTS)}')
    if kind in CYCLE_KINDS and not (s.period_s and s.period_s > 0.0):
        raise AnalysisError(f'a {kind} run needs its period: no period_s in run_info, '
                            'analyzer or reference parameters (give --period)')
    if not s.sample_rate_hz >= 0.0:
        raise AnalysisError(f'sample_rate_hz must be >= 0, got {s.sample_rate_hz!r}')
    if not (math.isfinite(s.start_s) and s.start_s >= 0.0):
        raise AnalysisError(f'start_s must be finite and >= 0, got {s.start_s!r}')
    return s


def _opt_float(v):
    return None if v is None else float(v)


def chirp_band(settings, df):
    """Return the (lo, hi) Hz a chirp excites, its edges two bins in, or None if unknown.

    Outside the sweep the input has no power and H1 is noise over noise (+150 dB bins at
    5 kHz); near its ends a Welch segment sees only part of the sweep (and the start
    transient), which biased the quick 1-300 Hz chirp's 4 Hz bin by -1.4 dB and made a
    1.8 dB "resonance" at 11 Hz of the plateau behind it (issue 21; the 0.1-100 Hz
    chirp's: 5.5 dB at 0.6 Hz). Two bins are the Hann window's half main lobe.
    """
    if settings.f0_hz is None or settings.f1_hz is None:
        return None
    lo, hi = sorted((float(settings.f0_hz), float(settings.f1_hz)))
    return lo + 2.0 * df, hi - 2.0 * df


def _parameter_value(v):
    # rcl_interfaces/ParameterValue: the field named by its type (ParameterType constants).
    fields = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
              5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
              8: 'double_array_value', 9: 'string_array_value'}
    name = fields.get(int(v.type))
    return None if name is None else jsonable(getattr(v, name))


def parameter_event_values(bag, topic='/parameter_events'):
    """({node: {name: value at first sight}}, [changes]) from the bag's /parameter_events.

    The value at first sight is the declaration (new_parameters) when the recording saw
    it, else the first change; changes are every changed_parameters entry, as dicts of
    log time (ns), node, name and value.
    """
    first = {}
    changes = []
    if topic not in bag.topics:
        return first, changes
    for _, msgtype, t_log, raw in bag.messages([topic]):
        ev = bag.deserialize(raw, msgtype)
        values = first.setdefault(ev.node, {})
        for p in ev.new_parameters:
            values.setdefault(p.name, _parameter_value(p.value))
        for p in ev.changed_parameters:
            value = _parameter_value(p.value)
            values.setdefault(p.name, value)
            changes.append({'log_time_ns': int(t_log), 'node': ev.node, 'name': p.name,
                            'value': value})
    return first, changes
