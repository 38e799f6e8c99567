"""hysteresis_analyzer: per-cycle hysteresis, tracking error and stroke, checked against limits.

Pairs `measurement`, `reference` and `drive` by stamp and feeds the core's CycleAnalyzer
(the same code the offline bag analysis runs). At the end of each reference cycle it
publishes `analysis` (JointState, one named entry per figure, value in `position`:
percent for *_percent, metres for the rest) and `diagnostics` (WARN when a limit is
exceeded, with a logged warning).

Its subscriptions are raw: each message is read from its CDR by ros/joint_state.py, for
the stamp and the entries the analysis needs, without building a JointState (the values
are the same doubles; docs/performance.md).
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState

from ..core.limits import MAX_DISPLACEMENT_M, MAX_VOLTAGE_V
from ..core.metrics import CycleAnalyzer
from ..ros.diagnostics import OK, status_array, WARN
from ..ros.guards import InputGuard
from ..ros.joint_state import decoding
from ..ros.messages import entry, joint_state, run_origin_ns
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.qos import lockstep_subscription
from ..schema.hysteresis_analyzer import SPECS
from ..schema.timing import stamp_to_ns
from ..schema.topics import ANALYSIS, ANALYSIS_FIGURES as FIGURES, DIAGNOSTICS, DRIVE, \
    MEASUREMENT, REFERENCE

# A measurement waits this long (in stamps: a second of samples) for its input.
UNPAIRED_WAIT_NS = 1_000_000_000


class HysteresisAnalyzer(Node):

    def __init__(self, **kwargs):
        super().__init__('hysteresis_analyzer', **kwargs)
        self.params = ParameterSet(self, SPECS)
        self.cycles = CycleAnalyzer(self.params['period_s'])
        rate = self.params['sample_rate_hz']
        self.grid_ns = int(round(1e9 / rate)) if rate > 0.0 else 0
        self.t0_ns = None
        self.last_ns = -1           # stamp of the last sample analysed
        self.meas = {}
        self.inputs = {}
        self.refs = {}
        self.results = []
        self.held_logged = False
        self.over_limit = 0         # cycles over a limit not logged yet
        self.last_warn = -math.inf
        self.guard = InputGuard(self)
        self.pub = self.create_publisher(JointState, ANALYSIS, 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        for topic, on in ((MEASUREMENT, self._on_measurement),
                          (REFERENCE, self._on_reference),
                          (DRIVE, self._on_drive)):
            if topic != DRIVE or self.params['input_signal'] == 'drive':
                lockstep_subscription(self, JointState, topic,
                                      decoding(on, self.guard.reject), raw=True)

    def _on_measurement(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.t0_ns is None:
            # The run's first sample is the origin, as for the reference generator: a
            # restarted analyzer cuts the cycles where the first one did.
            self.t0_ns = run_origin_ns(msg, t_ns, self.get_parameter('use_sim_time').value)
        if t_ns <= self.last_ns:
            return      # a re-sent step: already analysed
        y = self.guard.value(entry(msg, self.params['output_signal'], 'position'),
                             MAX_DISPLACEMENT_M, 'measurement')
        v = self.guard.value(entry(msg, self.params['output_signal'], 'effort'),
                             MAX_VOLTAGE_V, 'measurement_voltage')
        if not (math.isfinite(y) and math.isfinite(v)) or not self.guard.stamp(t_ns, None):
            return
        self.meas[t_ns] = y
        if self.params['input_signal'] == 'piezo_voltage':
            self.inputs[t_ns] = v
        self._drain()

    def _on_reference(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if t_ns <= self.last_ns or not self.guard.stamp(t_ns, None):
            return
        x = entry(msg, 'reference', 'position')
        if math.isfinite(x) and abs(x) > MAX_DISPLACEMENT_M:
            self.guard.reject('reference_out_of_range')
            return
        self.refs[t_ns] = x
        if self.params['input_signal'] == 'reference':
            self.inputs[t_ns] = x if math.isfinite(x) else entry(msg, 'reference', 'effort')
        self._drain()

    def _on_drive(self, msg):
        self.inputs[stamp_to_ns(msg.header.stamp)] = entry(msg, 'drive', 'effort')
        self._drain()

    def _drain(self):
        for t_ns in sorted(self.meas):
            if t_ns not in self.inputs:
                if (max(self.inputs, default=-1) > t_ns
                        or max(self.meas) - t_ns > UNPAIRED_WAIT_NS):
                    # Its input can no longer come (one publisher, in stamp order), or
                    # has not for a second of samples: sent before this analyzer's
                    # subscription matched, e.g. after a restart. Waiting would stall
                    # the analysis for good, the queue growing meanwhile.
                    del self.meas[t_ns]
                    self.guard.reject('sample_without_input')
                    continue
                break
            x = self.inputs.pop(t_ns)
            y = self.meas.pop(t_ns)
            self.last_ns = t_ns
            r = self.refs.get(t_ns, math.nan)
            for k in [k for k in self.refs if k <= t_ns]:
                del self.refs[k]
            on_grid = self.grid_ns == 0 or (t_ns - self.t0_ns) % self.grid_ns == 0
            if on_grid and math.isfinite(x):
                # Waveform time, as the offline analysis counts it.
                t = (t_ns - self.t0_ns) * 1e-9 - self.params['start_s']
                for res in self.cycles.add(t, x, y, r if math.isfinite(r) else None):
                    self._report(res, t_ns)
                if self.cycles.held_from is not None and not self.held_logged:
                    self.held_logged = True
                    self.get_logger().info(
                        f'the reference is held from cycle {self.cycles.held_from} on: '
                        f'analysis ended after {len(self.results)} cycles')
        for k in [k for k in self.inputs if self.meas and k < min(self.meas)]:
            del self.inputs[k]

    def _report(self, res, t_ns):
        self.results.append(res)
        values = (res.index, res.hysteresis_percent, res.hysteresis_input_axis_percent,
                  res.max_tracking_error, res.rms_tracking_error, res.peak_to_peak,
                  res.hysteresis_thesis_percent)
        self.pub.publish(joint_state(t_ns, FIGURES, values))
        problems = []
        if res.hysteresis_percent > self.params['hysteresis_limit_percent']:
            problems.append(f'hysteresis {res.hysteresis_percent:.2f} % > '
                            f'{self.params["hysteresis_limit_percent"]:.2f} %')
        lim = self.params['tracking_limit_m']
        if lim > 0.0 and res.max_tracking_error > lim:
            problems.append(f'tracking error {res.max_tracking_error * 1e6:.3f} um > '
                            f'{lim * 1e6:.3f} um')
        if res.peak_to_peak > self.params['stroke_limit_m']:
            problems.append(f'stroke {res.peak_to_peak * 1e6:.2f} um > '
                            f'{self.params["stroke_limit_m"] * 1e6:.2f} um')
        self.diag_pub.publish(status_array(
            t_ns, self.get_fully_qualified_name(), WARN if problems else OK,
            '; '.join(problems) or f'cycle {res.index} within limits',
            [(k, repr(float(v))) for k, v in zip(FIGURES, values)], 'analysis'))
        if problems:
            self._warn(res.index, problems)

    def _warn(self, index, problems):
        # A run meant to exceed a limit (open loop: ~14 %) must not fill the console with
        # one line per cycle (issue 21): the first, then at most one per warn_period_s.
        self.over_limit += 1
        period = self.params['warn_period_s']
        now = time.monotonic()
        if period <= 0.0 or now - self.last_warn < period:
            return
        more = (f' ({self.over_limit} cycles over a limit since the last line)'
                if self.over_limit > 1 else '')
        self.get_logger().warning(f'cycle {index}: ' + '; '.join(problems) + more)
        self.last_warn = now
        self.over_limit = 0


def main(args=None):
    run_node(HysteresisAnalyzer, args)


if __name__ == '__main__':
    main()
