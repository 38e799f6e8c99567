"""reference_generator: the displacement (or voltage) reference, one sample per control step.

Driven by the plant's `measurement`: for the sample stamped t_k it publishes the reference
for t_k (if not sent yet) and for the next `lookahead_steps` steps, so the reference and
the compensator's feedforward are already at the controller when the next measurement
arrives (a step then needs only the two hops plant → controller → plant). Time counts
from 0 in simulated time, from the run's first sample on the wall clock (the measurement's
`run_time` tells it, so a restarted generator goes on with the same waveform). With
`start_s` the waveform starts that late and the reference holds its start value before.
With `min_subscribers` the first reference waits until that many subscribers are matched
to this publisher: a subscriber that matched late (the analyzer, whose cycle 0 would
lack its start) loses nothing, and the plant's re-send of the unanswered first step
starts the run.
"""


import math

from rclpy.node import Node
from sensor_msgs.msg import JointState

from .common import (entry, InputGuard, LOCKSTEP_RATE_HZ, lockstep_publisher,
                     lockstep_subscription, MAX_DISPLACEMENT_M, Param, ParameterSet,
                     REALTIME_RATE_HZ, run_node, run_origin_ns, STAMP_LEAD_S, StampBound,
                     stamp_to_ns)
from ..core import thesis
from ..core.signals import make_reference
from ..ros.joint_state import build, decoding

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
          'see `reference` (lockstep: the plant re-sends a step nobody answered, so the '
          'start waits; in real time the commands would be late instead; 0: no wait)', '',
          'DDS matches each publisher-subscriber pair on its own: a subscriber the graph '
          'shows may not be matched to this publisher yet', min=0, max=100),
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


class ReferenceGenerator(Node):

    def __init__(self, **kwargs):
        super().__init__('reference_generator', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        self.reference = reference_from(self.params.values)
        rate = self.params['control_rate_hz']
        if rate <= 0.0:
            sim = self.get_parameter('use_sim_time').value
            rate = LOCKSTEP_RATE_HZ if sim else REALTIME_RATE_HZ
        self.step_ns = int(round(1e9 / rate))
        self.lookahead_ns = self.step_ns * self.params['lookahead_steps']
        self.t0_ns = None
        self.last_sent_ns = None
        self.last_meas_ns = None
        self.sent = {}          # stamp ns -> message, the last two, for re-sending
        self.waiting_logged = False
        sim = self.get_parameter('use_sim_time').value
        self.bound = StampBound(self, sim, self.params['max_stamp_lead_s'])
        self.guard = InputGuard(self, diagnostics=True)
        self.pub = lockstep_publisher(self, JointState, 'reference')
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        lockstep_subscription(self, JointState, 'measurement', decoding(
            self._on_measurement if sim else self._on_measurement_info, self.guard.reject,
            not sim), raw=True)

    def _validate(self, merged):
        if 0.0 < merged['control_rate_hz'] < 10.0:
            return 'control_rate_hz must be 0 (the default) or >= 10 Hz'
        try:
            reference_from(merged)
        except (ValueError, TypeError) as e:
            return str(e)
        return reach_problem(merged)

    def _apply(self, changed):
        self.reference = reference_from(self.params.values)

    def _message(self, t_ns):
        t = (t_ns - self.t0_ns) * 1e-9 - self.params['start_s']
        value = float(self.reference.value(max(t, 0.0)))
        # CDR bytes with their fields, no JointState built per step (ros/joint_state.py).
        if self.reference.unit == 'm':
            return build(t_ns, ('reference',), position=(value,))
        return build(t_ns, ('reference',), effort=(value,))

    def _publish(self, t_ns):
        msg = self._message(t_ns)
        self.pub.publish(msg.cdr)
        self.last_sent_ns = t_ns
        self.sent[t_ns] = msg
        for k in [k for k in self.sent if k < t_ns - self.lookahead_ns]:
            del self.sent[k]

    def _on_measurement_info(self, msg, info):
        self._on_measurement(msg, info.get('source_timestamp') or None)

    def _on_measurement(self, msg, published_ns=None):
        t_ns = stamp_to_ns(msg.header.stamp)
        # Only a well-formed plant sample may pace the reference.
        for name in ('strain_gauge', 'laser'):
            if not math.isfinite(self.guard.value(entry(msg, name, 'position'),
                                                  MAX_DISPLACEMENT_M, 'measurement')):
                return
        if not self.guard.stamp(t_ns, None, self.bound, published_ns):
            return
        self.bound.observe(t_ns, published_ns)
        if self.last_sent_ns is None:
            matched, wanted = self.pub.get_subscription_count(), self.params['min_subscribers']
            if matched < wanted:
                if not self.waiting_logged:
                    self.get_logger().info(f'first reference held: {matched} of '
                                           f'{wanted} subscribers matched (min_subscribers)')
                    self.waiting_logged = True
                return
        if self.t0_ns is None:
            self.t0_ns = run_origin_ns(msg, t_ns, self.get_parameter('use_sim_time').value)
        if t_ns < self.t0_ns:
            self.guard.reject('stamp_before_start')
            return
        if self.last_meas_ns is not None and t_ns <= self.last_meas_ns:
            # The plant re-sent a stalled step (e.g. a subscriber that matched late):
            # send what it needs again; the controller pairs by stamp, so this is harmless.
            # Or a sample after a forged one stamped ahead (within max_stamp_lead_s): the
            # waveform is a function of the stamp, so its steps are sent as if in order.
            for ahead in range(t_ns, t_ns + self.lookahead_ns + 1, self.step_ns):
                msg = self.sent.get(ahead)
                self.pub.publish((msg if msg is not None else self._message(ahead)).cdr)
            return
        self.last_meas_ns = t_ns
        for ahead in range(t_ns, t_ns + self.lookahead_ns + 1, self.step_ns):
            if self.last_sent_ns is None or ahead > self.last_sent_ns:
                self._publish(ahead)


def main(args=None):
    run_node(ReferenceGenerator, args)


if __name__ == '__main__':
    main()
