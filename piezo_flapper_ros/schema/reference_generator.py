"""reference_generator's parameters, the reach check and the core Reference they build."""

from ..core import thesis
from ..core.signals import make_reference
from .params import Param
from .timing import STAMP_LEAD_S

KINDS = ('sine', 'triangle', 'ramp', 'step', 'chirp')

SPECS = [
    Param('kind', 'sine', 'Reference waveform', '', 'Sections 4.2-4.4', choices=KINDS),
    Param('unit', 'm', "'m': displacement at the flapper; 'V': piezo voltage (open loop)", '',
          'REP 103', choices=('m', 'V')),
    Param('amplitude', 7.5e-6, 'Amplitude (half peak-to-peak) of sine/triangle/chirp; step '
          'height', 'm or V', 'Table 16: 0-15 um', min=-200.0, max=200.0),
    Param('offset', 7.5e-6, 'Offset (sine/triangle: mean; step/chirp: start value)', 'm or V',
          'Table 16: 0-15 um', min=-200.0, max=200.0),
    Param('frequency_hz', 1.0, 'Sine/triangle frequency', 'Hz', 'Table 16: 0.05/1/10 Hz',
          min=1e-4, max=1e4),
    Param('cycles', 5, 'Number of periods (sine, triangle, ramp)', '', 'Section 4.3: 5 cycles',
          min=1, max=100000),
    Param('high', thesis.RAMP_HIGH_INPUT_V * thesis.AMP_GAIN, 'Ramp start/end value', 'm or V',
          'Fig. 59: 2.5 V at the amplifier input = 50 V at the piezo', min=-200.0, max=200.0),
    Param('low', 0.0, 'Ramp turning value', 'm or V', 'Fig. 59: 0 V', min=-200.0, max=200.0),
    Param('leg_s', thesis.RAMP_LEG_S, 'Ramp time for each way', 's', 'Fig. 59: 10 s', min=1e-4,
          max=1e5),
    Param('t_step', 0.002, 'Step time', 's', '', min=0.0, max=1e5),
    Param('duration_s', 0.02, 'Length of a step or chirp run', 's',
          'Section 4.4: chirp 100 s', min=1e-4, max=1e6),
    Param('f0_hz', thesis.CHIRP_F0_HZ, 'Chirp start frequency', 'Hz', 'Section 4.4: 0.1 Hz',
          min=1e-4, max=1e5),
    Param('f1_hz', thesis.CHIRP_F1_HZ, 'Chirp end frequency', 'Hz',
          'Section 4.4: 100 Hz; Appendix D: 2000 Hz', min=1e-4, max=1e5),
    Param('method', 'linear', 'Chirp frequency law', '', '', choices=('linear', 'logarithmic')),
    Param('start_s', 0.0, 'Plant time the waveform starts at; before it the reference holds '
          "the waveform's start value (a settle period: the loop's first round trips, the "
          "hysteresis_analyzer's start_s)", 's', '', min=0.0, max=1e5, read_only=True),
    Param('control_rate_hz', 0.0, "Step rate, the same as the plant's: sets the lookahead "
          "step (0: the plant's default, 10 kHz in simulated time, 1 kHz in real time)", 'Hz',
          'plant_simulator.control_rate', min=0.0, max=1e5, read_only=True),
    Param('lookahead_steps', 2, 'Steps ahead of the plant the reference is sent, so the '
          'reference and feedforward wait at the controller (docs/performance.md)', '', '',
          min=0, max=100, read_only=True),
    Param('min_subscribers', 0, 'Send the first reference only once this many subscribers '
          'see `reference` (0: no wait)', '', 'docs/faults.md, "Parameters in detail"',
          min=0, max=100),
    Param('max_stamp_lead_s', STAMP_LEAD_S, "A measurement stamped more than this ahead of "
          "the plant's time as this node knows it is refused (pi_controller's parameter)",
          's', 'docs/faults.md, "Stamps ahead of the plant"', min=1e-4, max=1.0,
          read_only=True),
]


# What the stack can do: no drive moves the flapper beyond the APA60SM's free stroke
# (Table 6: 82 um) either way, and the amplifier puts out -20...+150 V (Section 3.6). A
# reference outside is refused when set: a loop asked for it only winds up at the limit.
REACH = {'m': (-thesis.APA_FREE_STROKE_M, thesis.APA_FREE_STROKE_M),
         'V': (thesis.AMP_OUTPUT_MIN_V, thesis.AMP_OUTPUT_MAX_V)}


def reference_extremes(values):
    """Return the (lowest, highest) value the waveform of these parameters takes."""
    kind = values['kind']
    if kind == 'ramp':
        ends = (values['high'], values['low'])
    elif kind == 'step':
        ends = (values['offset'], values['offset'] + values['amplitude'])
    else:
        ends = (values['offset'] - abs(values['amplitude']),
                values['offset'] + abs(values['amplitude']))
    return min(ends), max(ends)


def reach_problem(values):
    """Return why the waveform leaves what the stack can do (REACH), or ''."""
    lo, hi = reference_extremes(values)
    a, b = REACH[values['unit']]
    if lo < a or hi > b:
        return (f"the {values['kind']} reference spans [{lo:g}, {hi:g}] {values['unit']}, "
                f"beyond what the stack can do, [{a:g}, {b:g}] {values['unit']} (Table 6 "
                'free stroke, Section 3.6 amplifier range)')
    return ''


def reference_from(values):
    """Build the core Reference from the node's parameter values (ValueError if invalid)."""
    kind = values['kind']
    common = {'unit': values['unit']}
    if kind in ('sine', 'triangle'):
        kw = dict(amplitude=values['amplitude'], offset=values['offset'],
                  frequency_hz=values['frequency_hz'], cycles=values['cycles'])
    elif kind == 'ramp':
        kw = dict(high=values['high'], low=values['low'], leg_s=values['leg_s'],
                  cycles=values['cycles'])
    elif kind == 'step':
        kw = dict(amplitude=values['amplitude'], offset=values['offset'],
                  t_step=values['t_step'], duration=values['duration_s'])
    else:
        kw = dict(amplitude=values['amplitude'], offset=values['offset'],
                  f0_hz=values['f0_hz'], f1_hz=values['f1_hz'],
                  duration=values['duration_s'], method=values['method'])
    return make_reference(kind, **kw, **common)
