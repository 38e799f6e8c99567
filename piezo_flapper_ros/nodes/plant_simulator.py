"""plant_simulator: the simulated APA60SM + flapper, owner of /clock in simulated time.

Lockstep (simulated time): publish /clock and `measurement` for step k, wait for the
`drive` stamped t_k, integrate to t_k+1, repeat. Nothing depends on machine load, so the
same seed gives the same bag in one process or many. Real time: the same step on a wall
timer; a command that has not arrived by the next tick is counted as late and the last
one is held (the count is published on `diagnostics`).
"""

from dataclasses import fields, replace
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from .common import (entry, joint_state, lockstep_publisher, lockstep_subscription,
                     ns_to_stamp, Param, ParameterSet, run_node, stamp_to_ns)
from ..core.bouc_wen import BoucWenParams
from ..core.plant import AMPLIFIER_MODES, Plant, PlantParams

_D = PlantParams()
_BW = BoucWenParams()

# Plant model parameters: names are PlantParams fields (bouc_wen_* for the hysteresis).
MODEL_SPECS = [
    Param('bouc_wen_A', _BW.A, 'Bouc-Wen loop-width parameter A', 'm/V',
          'Table 12 (0.2023 um/V)', min=1e-12, max=1e-5),
    Param('bouc_wen_B', _BW.B, 'Bouc-Wen parameter B (beta)', '1/V', 'Table 12', min=0.0,
          max=10.0),
    Param('bouc_wen_C', _BW.C, 'Bouc-Wen parameter C (gamma)', '1/V', 'Table 12', min=-10.0,
          max=10.0),
    Param('bouc_wen_d', _BW.d, 'Piezo constant d of y = d*V - h', 'm/V', 'Table 12 (0.6025 um/V)',
          min=1e-12, max=1e-4),
    Param('bouc_wen_n', _BW.n, 'Bouc-Wen smoothness exponent n', '1', 'Section 3.4.3: n = 1',
          min=1.0, max=5.0),
    Param('mode_hz', _D.mode_hz, 'Assembled fundamental mode of APA + flapper', 'Hz',
          'Section 3.7: 1645 Hz by chirp', min=10.0, max=1e5),
    Param('damping_ratio', _D.damping_ratio, 'Damping ratio of the mode', '1',
          'Table 11: b/(2 sqrt(k m)) = 0.172', min=0.0, max=5.0),
    Param('coupling', _D.coupling, 'Static fraction of free stroke left under the flapper '
          'load, K_APA/(K_APA+K_flapper)', '1', 'Section 3.5.2: 1.264/(1.264+0.58)',
          min=1e-3, max=1.0),
    Param('lever', _D.lever, 'Nozzle-point displacement per APA-tip displacement, d_f/d_p', '1',
          'Table 13: 3.6/4.5', min=1e-3, max=10.0),
    Param('amplifier_mode', _D.amplifier_mode, 'Amplifier driving the stack', '',
          'Section 3.6 (LA75C voltage) / Section 4.3 (charge)', choices=AMPLIFIER_MODES),
    Param('v_min', _D.v_min, 'Lowest amplifier output (piezo) voltage', 'V',
          'Section 3.6: -20 V', min=-20.0, max=150.0),
    Param('v_max', _D.v_max, 'Highest amplifier output (piezo) voltage', 'V',
          'Section 3.6: +150 V', min=-20.0, max=150.0),
    Param('slew_v_per_s', _D.slew_v_per_s, 'Amplifier slew limit, current limit / capacitance',
          'V/s', 'Section 3.6 2.4 A, Table 6 1.55 uF', min=1.0, max=1e9),
    Param('amp_bandwidth_hz', _D.amp_bandwidth_hz, 'Amplifier first-order bandwidth', 'Hz',
          'full-power bandwidth slew/(pi*170 V), docs/model.md', min=1.0, max=1e6),
    Param('charge_hysteresis_factor', _D.charge_hysteresis_factor,
          'Charge drive: share of the voltage-drive hysteresis left above the corner', '1',
          'fitted to Table 17, docs/model.md', min=0.0, max=1.0),
    Param('charge_corner_hz', _D.charge_corner_hz,
          'Charge drive: DC-stabilisation corner below which the stack is voltage driven',
          'Hz', 'fitted to Table 17, docs/model.md', min=1e-4, max=1e3),
    Param('internal_rate_hz', _D.internal_rate_hz, 'Internal integration rate of the plant',
          'Hz', 'docs/model.md', min=1e3, max=1e7, read_only=True),
    Param('strain_gauge_rate_hz', _D.strain_gauge_rate_hz,
          'Strain-gauge sample rate (0: every control step)', 'Hz', 'Section 3.6 (SG75)',
          min=0.0, max=1e6, read_only=True),
    Param('laser_rate_hz', _D.laser_rate_hz, 'Laser (ILD2300) sample rate (0: every control '
          'step)', 'Hz', 'Section 1.4: 1000 Hz', min=0.0, max=1e6, read_only=True),
    Param('strain_gauge_noise_m', _D.strain_gauge_noise_m, 'Strain-gauge noise, 1 sigma', 'm',
          'Section 3.7: ~0.1 um amplitude read as 3 sigma', min=0.0, max=1e-5),
    Param('laser_noise_m', _D.laser_noise_m, 'Laser noise, 1 sigma', 'm',
          'Section 3.7: ~0.1 um amplitude read as 3 sigma', min=0.0, max=1e-5),
    Param('strain_gauge_quantum_m', _D.strain_gauge_quantum_m, 'Strain-gauge quantisation step',
          'm', 'Table 6: 1 nm resolution', min=0.0, max=1e-6),
    Param('laser_quantum_m', _D.laser_quantum_m, 'Laser quantisation step', 'm',
          'Table 6: 1 nm resolution', min=0.0, max=1e-6),
    Param('seed', _D.seed, 'Seed of the sensor noise (runs are reproducible)', '', '',
          min=0, max=2**31 - 1, read_only=True),
]

RUN_SPECS = [
    Param('control_rate_hz', 10000.0, 'Control step rate (one drive command per step)', 'Hz',
          'docs/model.md: Table 7 needs several kHz', min=10.0, max=1e5, read_only=True),
    Param('time_mode', 'lockstep', 'lockstep: simulated time, plant owns /clock; realtime: '
          'wall-clock steps', '', '', choices=('lockstep', 'realtime'), read_only=True),
    Param('running', True, 'Step the plant (false: hold, for a runner that starts it '
          'once the graph is up)', '', ''),
    Param('min_subscribers', 1, 'Start only when this many subscribers see `measurement`',
          '', '', min=0, max=100),
    Param('duration_s', 0.0, 'Stop stepping after this much plant time (0: never)', 's', '',
          min=0.0, max=1e6),
    Param('lockstep_timeout_s', 1.0, 'Wall time without the drive for the current step '
          'before the measurement is published again', 's', '', min=0.01, max=60.0),
    Param('command_timeout_s', 0.05, 'Real time: no fresh drive for this long drives the '
          'stack to safe_voltage and raises a fault', 's', 'Section 3.6 emergency stop',
          min=1e-4, max=10.0),
    Param('safe_voltage', 0.0, 'Voltage applied on a command timeout', 'V', '', min=-20.0,
          max=150.0),
    Param('clock_period_s', 1e-3, 'Lockstep: publish /clock every this much plant time (the '
          'other nodes pair by stamp, so their clocks only need to follow, not lead)', 's',
          'docs/performance.md', min=0.0, max=1.0, read_only=True),
    Param('diagnostics_period_s', 0.1, 'Period of the diagnostics message (plant time)', 's',
          '', min=1e-3, max=100.0),
]

_BW_FIELDS = {f.name for f in fields(BoucWenParams)}
_PLANT_FIELDS = {f.name for f in fields(PlantParams)} - {'bouc_wen'}


def plant_params_from(values):
    """Build PlantParams from a parameter dict (unknown names ignored)."""
    bw = BoucWenParams(**{k[len('bouc_wen_'):]: v for k, v in values.items()
                          if k.startswith('bouc_wen_') and k[len('bouc_wen_'):] in _BW_FIELDS})
    kw = {k: v for k, v in values.items() if k in _PLANT_FIELDS}
    kw['seed'] = int(kw.get('seed', 0))
    return replace(PlantParams(**kw), bouc_wen=bw)


class PlantSimulator(Node):

    def __init__(self, **kwargs):
        super().__init__('plant_simulator', **kwargs)
        self.params = ParameterSet(self, MODEL_SPECS + RUN_SPECS, self._validate, self._apply)
        self.plant = Plant(plant_params_from(self.params.values))
        self.lockstep = self.params['time_mode'] == 'lockstep'
        self.dt = 1.0 / self.params['control_rate_hz']
        self.dt_ns = int(round(self.dt * 1e9))
        self.k = 0
        self.command = 0.0
        self.pending = {}            # stamp ns -> drive voltage (real time: latest wins)
        self.counts = {'steps': 0, 'late_commands': 0, 'stale_commands': 0,
                       'rejected_commands': 0, 'republished': 0, 'timeouts': 0}
        self.started = False
        self.fault = ''
        self.clock_pub = self.create_publisher(Clock, '/clock', 10) if self.lockstep else None
        self.meas_pub = lockstep_publisher(self, JointState, 'measurement')
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        lockstep_subscription(self, JointState, 'drive', self._on_drive)
        self.stamp_ns = 0
        self.clock_every = max(1, int(round(self.params['clock_period_s'] / self.dt)))
        self._next_clock_k = 0
        self._last_progress = _monotonic()
        self._last_command_wall = _monotonic()
        self._next_diag = 0.0
        if self.lockstep:
            # Wall-clock poll: start once the graph is up, re-publish if a step stalls.
            self.create_timer(0.01, self._lockstep_poll)
        else:
            self.create_timer(self.dt, self._realtime_tick)

    # -- parameters -------------------------------------------------------------------
    def _validate(self, merged):
        if merged['v_min'] >= merged['v_max']:
            return (f'v_min must be below v_max (got v_min={merged["v_min"]}, '
                    f'v_max={merged["v_max"]})')
        try:
            problems = plant_params_from(merged).problems()
        except (TypeError, ValueError) as e:
            return str(e)
        return '; '.join(problems)

    def _apply(self, changed):
        if any(name in _PLANT_FIELDS or name.startswith('bouc_wen_') for name in changed):
            self.plant.set_params(plant_params_from(self.params.values))

    # -- stepping ---------------------------------------------------------------------
    def _t_ns(self):
        # Lockstep: the simulated clock this node publishes. Real time: the node clock
        # at the tick that made the current measurement.
        return self.k * self.dt_ns if self.lockstep else self.stamp_ns

    def _publish_step(self):
        t_ns = self._t_ns()
        if self.clock_pub is not None and self.k >= self._next_clock_k:
            self._next_clock_k = self.k + self.clock_every
            c = Clock()
            ns_to_stamp(c.clock, t_ns)
            self.clock_pub.publish(c)
        o = self.plant.output
        self.meas_pub.publish(joint_state(t_ns, ('strain_gauge', 'laser'),
                                          (o.strain_gauge, o.laser), (o.v_piezo, o.v_piezo)))
        if self.k * self.dt >= self._next_diag:
            self._next_diag += self.params['diagnostics_period_s']
            self._publish_diagnostics(t_ns)

    def _graph_ready(self):
        return self.meas_pub.get_subscription_count() >= self.params['min_subscribers']

    def _finished(self):
        d = self.params['duration_s']
        return d > 0.0 and self.k * self.dt >= d - 1e-12

    def _lockstep_poll(self):
        if not self.params['running']:
            return
        if not self.started:
            if self._graph_ready():
                self.started = True
                self._publish_step()
                self._last_progress = _monotonic()
            return
        if self._finished():
            return
        if _monotonic() - self._last_progress > self.params['lockstep_timeout_s']:
            self.counts['republished'] += 1
            self._publish_step()
            self._last_progress = _monotonic()

    def _on_drive(self, msg):
        v = entry(msg, 'drive', 'effort')
        if not math.isfinite(v):
            self.counts['rejected_commands'] += 1
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.lockstep:
            if not self.started or t_ns != self._t_ns() or self._finished():
                self.counts['stale_commands'] += 1
                return
            self.command = v
            self.plant.step(v, self.dt)
            self.k += 1
            self.counts['steps'] += 1
            self._last_progress = _monotonic()
            self._publish_step()
        else:
            self.pending[t_ns] = v

    def _realtime_tick(self):
        if not self.params['running'] or self._finished():
            return
        now = _monotonic()
        if not self.started:
            if not self._graph_ready():
                return
            self.started = True
            self._last_command_wall = now
            # Stamps on a fixed grid from the start: the reference generator's lookahead
            # and the controller's pairing need t_k + 1/rate to be the next stamp.
            self._t0_ns = self.get_clock().now().nanoseconds
        else:
            prev = self._t_ns()
            if prev in self.pending:
                self.command = self.pending.pop(prev)
                self._last_command_wall = now
                self.fault = ''
            else:
                self.counts['late_commands'] += 1
            self.pending = {t: v for t, v in self.pending.items() if t > prev}
            if now - self._last_command_wall > self.params['command_timeout_s']:
                if not self.fault:
                    self.counts['timeouts'] += 1
                    self.get_logger().error('no drive command within command_timeout_s: '
                                            'driving to safe_voltage')
                self.fault = 'command timeout'
                self.command = self.params['safe_voltage']
            self.plant.step(self.command, self.dt)
            self.k += 1
            self.counts['steps'] += 1
        self.stamp_ns = self._t0_ns + self.k * self.dt_ns
        self._publish_step()

    def _publish_diagnostics(self, t_ns):
        arr = DiagnosticArray()
        ns_to_stamp(arr.header.stamp, t_ns)
        st = DiagnosticStatus(name=self.get_fully_qualified_name(), hardware_id='simulator')
        st.level = DiagnosticStatus.ERROR if self.fault else DiagnosticStatus.OK
        st.message = self.fault or 'ok'
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.counts.items()]
        arr.status = [st]
        self.diag_pub.publish(arr)


def _monotonic():
    import time
    return time.monotonic()


def main(args=None):
    run_node(PlantSimulator, args)


if __name__ == '__main__':
    main()
