"""plant_simulator: the simulated APA60SM + flapper, owner of /clock in simulated time.

Lockstep (simulated time): publish /clock and `measurement` for step k, wait for the
`drive` stamped t_k, integrate to t_k+1, repeat. Nothing depends on machine load, so the
same seed gives the same bag in one process or many. A lockstep watchdog guards the
stall: no drive for the current step within `lockstep_watchdog_s` of wall time raises a
'command timeout' fault (diagnostics ERROR, `timeouts` counted, logged once) and the plant
steps on its own at `safe_voltage`, one control step per 10 ms wall poll (`safe_steps`),
so simulated time goes on and the bag shows the stack discharging; the first drive
answering any sample published in the fault clears it and lockstep resumes. Without a
fault none of this touches the run. Real time: the same step on a wall
timer; a command that has not arrived by the next tick is counted as late and the last
one is held (the count is published on `diagnostics`). With `publish_applied`, every
control interval's command and the age of the sample it answers go out on
`applied_drive` (after the step's sample), the run's timing interval by interval.
"""

import collections
from dataclasses import fields, replace
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.node import Node
from rclpy.timer import TimerInfo
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from .common import (entry, joint_state, LOCKSTEP_RATE_HZ, lockstep_publisher,
                     lockstep_subscription, MAX_VOLTAGE_V, ns_to_stamp, Param, ParameterSet,
                     REALTIME_RATE_HZ, run_node, RUN_TIME, shared_clock, stamp_to_ns)
from ..core.bouc_wen import BoucWenParams
from ..core.drive_select import DriveSelectParams
from ..core.plant import AMPLIFIER_MODES, Plant, PlantParams
from ..core.rate_dependent import RateLaw
from ..ros.joint_state import build, clock_cdr, decoding

_D = PlantParams()
_BW = BoucWenParams()
_RL = _D.rate_law
_DS = _D.drive_select
# Nested settings, flattened into parameters as <prefix>_<field>.
_NESTED = {'rate_law': RateLaw, 'drive_select': DriveSelectParams}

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
    Param('amplifier_mode', _D.amplifier_mode, 'Amplifier driving the stack (auto: '
          'chosen from the drive frequency, docs/beyond_thesis_plant.md)', '',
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
          'fitted to Table 17 on the assembly, docs/model.md section 6', min=0.0, max=1.0),
    Param('charge_corner_hz', _D.charge_corner_hz,
          'Charge drive: DC-stabilisation corner below which the stack is voltage driven',
          'Hz', 'fitted to Table 17 on the assembly, docs/model.md section 6', min=1e-4,
          max=1e3),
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
    # Beyond the thesis (issue 10, docs/beyond_thesis_plant.md); the defaults change nothing.
    Param('rate_dependent', _D.rate_dependent, 'Bouc-Wen A follows the input rate (the '
          "hysteresis growth of Table 15), else Table 12's fixed set", '',
          'docs/beyond_thesis_plant.md'),
    Param('rate_law_hys_ref_percent', _RL.hys_ref_percent, 'Rate law: open-loop 0-150 V '
          'hysteresis at 1 Hz', '%', 'least squares on Table 15', min=0.1, max=50.0),
    Param('rate_law_slope_percent_per_decade', _RL.slope_percent_per_decade,
          'Rate law: hysteresis growth per decade of frequency', '%/decade',
          'least squares on Table 15', min=-20.0, max=20.0),
    Param('drive_select_crossover_hz', _DS.crossover_hz, "amplifier_mode 'auto': voltage "
          'drive below, charge drive above this dominant drive frequency', 'Hz',
          'Section 5.3: 10 Hz', min=0.01, max=1e4),
    Param('drive_select_boundary', _DS.boundary, "amplifier_mode 'auto': the side the "
          'crossover frequency itself belongs to', '', 'Table 16 ran 10 Hz on voltage drive',
          choices=('voltage', 'charge')),
    Param('drive_select_min_dwell_s', _DS.min_dwell_s, "amplifier_mode 'auto': least time "
          'between two hand-overs', 's', '5 cycles at 10 Hz (Tables 16/17)', min=0.0,
          max=100.0),
    Param('max_handover_step_v', _D.max_handover_step_v, 'Largest stack-voltage change a '
          'voltage/charge hand-over adds per control step', 'V',
          '0.1 um sensor noise (Section 3.7) / (d coupling lever)', min=1e-3, max=170.0),
    # The thesis's hardware against its model (issue 18, docs/model.md section 9).
    Param('flapper_mounted', _D.flapper_mounted, 'The flapper is mounted on the APA (false: '
          'the bare APA, coupling and lever 1, laser on the APA tip, none of the assembly '
          'terms below)', '', 'Section 3.4.5 and 4.2: Table 12 and Table 15 were measured '
          'on the bare APA, Fig. 60 and Tables 16-17 on the assembly'),
    Param('assembly_hysteresis_factor', _D.assembly_hysteresis_factor, "Mounted assembly's "
          "Bouc-Wen A over the bare APA's (bouc_wen_A)", '1', 'Fig. 60 (12.6 % open loop, '
          '5.26 % with the bare-APA compensator) and Table 16 at 10 Hz (7 % PI, 2 % PI + '
          'compensator), docs/model.md section 9', min=0.01, max=10.0),
    Param('assembly_shape_factor', _D.assembly_shape_factor, "Mounted assembly's Bouc-Wen B "
          "over the bare APA's (bouc_wen_B)", '1', 'Fig. 60 and Table 16 at 10 Hz, fitted '
          'with assembly_hysteresis_factor, docs/model.md section 9', min=0.01, max=10.0),
    Param('flapper_hysteresis_m', _D.flapper_hysteresis_m, 'Half-width of the play (lost '
          'motion) between the APA tip (strain gauge) and the nozzle point (laser), at the '
          'nozzle point', 'm', 'Table 16 at 0.05 Hz (1.0-1.3 %) and at 10 Hz (2 %, PI + '
          'compensator) closed on the gauge, docs/model.md section 9', min=0.0, max=5e-6),
]

RUN_SPECS = [
    Param('control_rate_hz', 0.0, 'Control step rate (one drive command per step; 0: the '
          'time mode\'s default, 10 kHz lockstep, 1 kHz real time)', 'Hz',
          'docs/model.md: Table 7 needs several kHz in simulation; Section 1.4: the laser '
          'samples at 1 kHz, the rate this host sustains in real time (docs/performance.md)',
          min=0.0, max=1e5, read_only=True),
    Param('time_mode', 'lockstep', 'lockstep: simulated time, plant owns /clock; realtime: '
          'wall-clock steps', '', '', choices=('lockstep', 'realtime'), read_only=True),
    Param('running', True, 'Step the plant (false: hold, for a runner that starts it '
          'once the graph is up or paces it to its recorder)', '', ''),
    Param('min_subscribers', 1, 'Start only when this many subscribers see `measurement`',
          '', '', min=0, max=100),
    Param('duration_s', 0.0, 'Stop stepping after this much plant time (0: never)', 's', '',
          min=0.0, max=1e6),
    Param('lockstep_timeout_s', 1.0, 'Wall time without the drive for the current step '
          'before the measurement is published again', 's', '', min=0.01, max=60.0),
    Param('lockstep_watchdog_s', 5.0, 'Lockstep: wall time without the drive for the current '
          'step before the plant raises a command-timeout fault and steps on its own at '
          'safe_voltage, one step per 10 ms wall poll, until a drive comes back (0: off)', 's',
          'Section 3.6 emergency stop; 5 x lockstep_timeout_s so re-sending gets its chances '
          'first and a slow graph never trips it (docs/performance.md)', min=0.0, max=600.0),
    Param('command_timeout_s', 0.05, 'Real time: no fresh drive received for this long '
          'drives the stack to safe_voltage and raises a fault', 's',
          'Section 3.6 emergency stop', min=1e-4, max=10.0),
    Param('safe_voltage', 0.0, 'Voltage applied on a command timeout', 'V', '', min=-20.0,
          max=150.0),
    Param('clock_period_s', 1e-3, 'Lockstep: publish /clock every this much plant time (the '
          'other nodes pair by stamp, so their clocks only need to follow, not lead)', 's',
          'docs/performance.md', min=0.0, max=1.0, read_only=True),
    Param('publish_applied', False, 'Publish `applied_drive`: for every control interval, '
          'the voltage in force over it and the age of the sample it answered (the run\'s '
          'real-time timing, interval by interval, for the bag)', '', 'docs/performance.md',
          read_only=True),
    Param('diagnostics_period_s', 0.1, 'Period of the diagnostics message (plant time)', 's',
          '', min=1e-3, max=100.0),
]

# `measurement` entries (position: m, m, 1 on charge drive, s since the run's first sample;
# effort: the stack voltage in every entry).
MEASUREMENT_NAMES = ('strain_gauge', 'laser', 'charge_drive', RUN_TIME)
# `applied_drive` entries, one message per control interval [t_j, t_j+1), stamped t_j:
# drive (effort: V in force; position: t_j minus the stamp of the sample it answers, s; nan
# for the safe voltage, or the 0 V before any drive) and sample (position: 1 when the sample
# stamped t_j was published, 0 when a late tick skipped it).
APPLIED_NAMES = ('drive', 'sample')
# Real-time figures (latency, tick lag) are percentiles over this many recent samples.
_WINDOW = 5000
# Lockstep: look for a second publisher on the clock topic this often (wall time, s).
CLOCK_CHECK_PERIOD_S = 1.0


def control_rate(values):
    """Return the control rate (Hz) a plant with these parameters steps at (0: the default)."""
    r = float(values['control_rate_hz'])
    if r > 0.0:
        return r
    return LOCKSTEP_RATE_HZ if values['time_mode'] == 'lockstep' else REALTIME_RATE_HZ


_BW_FIELDS = {f.name for f in fields(BoucWenParams)}
_PLANT_FIELDS = {f.name for f in fields(PlantParams)} - {'bouc_wen'}


def plant_params_from(values):
    """Build PlantParams from a parameter dict (unknown names ignored)."""
    bw = BoucWenParams(**{k[len('bouc_wen_'):]: v for k, v in values.items()
                          if k.startswith('bouc_wen_') and k[len('bouc_wen_'):] in _BW_FIELDS})
    kw = {k: v for k, v in values.items() if k in _PLANT_FIELDS and k not in _NESTED}
    kw['seed'] = int(kw.get('seed', 0))
    for prefix, cls in _NESTED.items():
        names = {f.name for f in fields(cls)}
        sub = {k[len(prefix) + 1:]: v for k, v in values.items() if k.startswith(prefix + '_')
               and k[len(prefix) + 1:] in names}
        kw[prefix] = cls(**sub)
    return replace(PlantParams(**kw), bouc_wen=bw)


class PlantSimulator(Node):

    def __init__(self, **kwargs):
        super().__init__('plant_simulator', **kwargs)
        self.params = ParameterSet(self, MODEL_SPECS + RUN_SPECS, self._validate, self._apply)
        self.plant = Plant(plant_params_from(self.params.values))
        self.lockstep = self.params['time_mode'] == 'lockstep'
        self.rate_hz = control_rate(self.params.values)
        self.dt = 1.0 / self.rate_hz
        self.dt_ns = int(round(self.dt * 1e9))
        self.k = 0
        self.command = 0.0
        self.pending = {}            # real time: stamp ns -> (drive V, received ns)
        self.counts = {'steps': 0, 'late_commands': 0, 'stale_commands': 0,
                       'rejected_commands': 0, 'republished': 0, 'timeouts': 0,
                       'safe_steps': 0}
        if not self.lockstep:
            self.counts.update({'samples': 0, 'in_time_commands': 0, 'missed_ticks': 0})
        self.latencies = collections.deque(maxlen=_WINDOW)   # real time: ns, sample -> drive
        self.tick_lags = collections.deque(maxlen=_WINDOW)   # real time: ns after grid point
        self._pub_ns = {}            # real time: stamp ns -> system time it was published
        self._cmd_stamp = -1         # real time: stamp of the sample the command answers
        self._drive_range = (math.inf, -math.inf)   # real time: extremes of drives taken
        self._last_applied = 0.0
        self._applied_step_max = 0.0
        self.started = False
        self._handover_pending = False
        self.fault = ''
        self.clock_pub = self.create_publisher(Clock, '/clock', 10) if self.lockstep else None
        self.meas_pub = lockstep_publisher(self, JointState, 'measurement')
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        self.applied_pub = (lockstep_publisher(self, JointState, 'applied_drive')
                            if self.params['publish_applied'] else None)
        self._applied = []           # applied_drive messages, sent after the sample
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        if self.lockstep:
            lockstep_subscription(self, JointState, 'drive',
                                  decoding(self._on_drive, self._refuse), raw=True)
        else:
            # With the message info: a drive is judged by when the middleware received
            # it, not by when this executor got round to it.
            self._drive_cb = decoding(self._on_drive_info, self._refuse, True)
            self.drive_sub = lockstep_subscription(self, JointState, 'drive',
                                                   self._drive_cb, raw=True)
        self.stamp_ns = 0
        self._t0_ns = 0
        self.clock_every = max(1, int(round(self.params['clock_period_s'] / self.dt)))
        self._next_clock_k = 0
        self._last_progress = _monotonic()
        # Lockstep watchdog: wall time the current step was first published, and the first
        # step the plant took on its own in the running fault (None: no fault).
        self._step_wall = _monotonic()
        self._held_drive = None     # lockstep: the drive that came while held
        self._fault_k = None
        self._last_command_wall = _monotonic()
        self._next_diag = 0.0
        self._next_clock_check = 0.0
        self._clock_shared = False
        if self.lockstep:
            # Wall-clock poll: start once the graph is up, re-publish if a step stalls.
            self.create_timer(0.01, self._lockstep_poll)
        else:
            self.create_timer(self.dt, self._realtime_tick)
            self._last_command_ns = 0

    # -- parameters -------------------------------------------------------------------
    def _validate(self, merged):
        if 0.0 < merged['control_rate_hz'] < 10.0:
            return f'control_rate_hz must be 0 (the default) or >= 10 Hz, got ' \
                   f'{merged["control_rate_hz"]}'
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

    def _publish_step(self, force_clock=False):
        t_ns = self._t_ns()
        # A re-sent or safe step carries /clock too: a node that joined late (a restarted
        # controller) refuses stamps far ahead of its clock until the clock catches up.
        if self.clock_pub is not None and (force_clock or self.k >= self._next_clock_k):
            self._next_clock_k = self.k + self.clock_every
            self.clock_pub.publish(clock_cdr(t_ns))
        o = self.plant.output
        if not self.lockstep:
            self._pub_ns[t_ns] = time.time_ns()
            self.counts['samples'] += 1
        # charge_drive: 1 while the stack is on charge drive (the adaptive compensator
        # keeps one estimate per drive and needs the drive of each sample, in step).
        charge = 1.0 if self.plant.drive_mode == 'charge' else 0.0
        # CDR bytes, no JointState built per step (ros/joint_state.py).
        self.meas_pub.publish(build(t_ns, MEASUREMENT_NAMES,
                                    (o.strain_gauge, o.laser, charge,
                                     (t_ns - self._t0_ns) * 1e-9),
                                    (o.v_piezo,) * 4).cdr)
        for m in self._applied:
            self.applied_pub.publish(m)
        self._applied.clear()
        if self._handover_pending:
            self._handover_pending = False
            self._publish_diagnostics(t_ns)
        if self.k * self.dt >= self._next_diag:
            self._next_diag = max(self._next_diag, 0.0) + self.params['diagnostics_period_s']
            self._publish_diagnostics(t_ns)

    def _graph_ready(self):
        return self.meas_pub.get_subscription_count() >= self.params['min_subscribers']

    def _finished(self):
        d = self.params['duration_s']
        return d > 0.0 and self.k * self.dt >= d - 1e-12

    def _lockstep_poll(self):
        now = _monotonic()
        if now >= self._next_clock_check:
            self._next_clock_check = now + CLOCK_CHECK_PERIOD_S
            self._check_clock()
        if not self.params['running']:
            # A hold is no silence of the controller: the watchdog and the re-send count
            # from the restart.
            self._step_wall = self._last_progress = _monotonic()
            return
        if self._held_drive is not None:
            v, self._held_drive = self._held_drive, None
            self._lockstep_step(v)
            return
        if not self.started:
            if self._graph_ready():
                self.started = True
                self._publish_step()
                self._last_progress = self._step_wall = _monotonic()
            return
        if self._finished():
            return
        now = _monotonic()
        watchdog = self.params['lockstep_watchdog_s']
        if self._fault_k is None and watchdog > 0.0 and now - self._step_wall > watchdog:
            self._raise_timeout()
        if self._fault_k is not None:
            # Simulated time goes on at safe_voltage, one step a poll, so the bag shows
            # the stack discharging and the controller keeps getting fresh samples.
            self.command = self.params['safe_voltage']
            self._record_applied(self._t_ns(), None)
            self._plant_step(self.command)
            self.k += 1
            self.counts['steps'] += 1
            self.counts['safe_steps'] += 1
            self._publish_step(force_clock=True)
            self._last_progress = now
        elif now - self._last_progress > self.params['lockstep_timeout_s']:
            self.counts['republished'] += 1
            self._publish_step(force_clock=True)
            self._last_progress = now

    def _check_clock(self):
        why = shared_clock(self)
        if why and not self._clock_shared:
            self.get_logger().error(why)
        self._clock_shared = bool(why)

    def _record_applied(self, t_ns, answered_ns, published=True):
        # What the amplifier got over [t_ns, t_ns + dt): the bag then shows each late or
        # safe interval, which the counts in `diagnostics` only sum up. Sent after the
        # step's sample (_publish_step), so the record never delays the loop's deadline.
        if self.applied_pub is None:
            return
        age = math.nan if answered_ns is None else (t_ns - answered_ns) * 1e-9
        self._applied.append(joint_state(t_ns, APPLIED_NAMES, (age, float(published)),
                                         (self.command, math.nan)))

    def _plant_step(self, v):
        n = self.plant.handover_count
        self.plant.step(v, self.dt)
        if self.plant.handover_count != n:
            # A hand-over goes into the bag at once, not at the next diagnostics period.
            self.get_logger().info(
                f'amplifier hand-over to {self.plant.drive_mode} drive at '
                f'{self._t_ns() * 1e-9:.4f} s (drive frequency '
                f'{self.plant.drive_f_hz:.2f} Hz)')
            self._handover_pending = True

    def _raise_timeout(self):
        self._fault_k = self.k
        self.fault = 'command timeout'
        self.counts['timeouts'] += 1
        self.get_logger().error(
            f'lockstep: no drive for t = {self._t_ns() * 1e-9:.6f} s within '
            f'lockstep_watchdog_s = {self.params["lockstep_watchdog_s"]} s: stepping at '
            f'safe_voltage = {self.params["safe_voltage"]} V until drives come back')
        self._publish_diagnostics(self._t_ns())

    def _clear_timeout(self):
        self.get_logger().info(
            f'lockstep: drives back after {self.k - self._fault_k} safe step(s)')
        self._fault_k = None
        self.fault = ''
        self._step_wall = _monotonic()
        self._publish_diagnostics(self._t_ns())

    def _refuse(self, kind):
        # Bytes on `drive` that are no JointState: a command refused, as an out-of-range one.
        self.counts['rejected_commands'] += 1

    def _on_drive(self, msg):
        v = entry(msg, 'drive', 'effort')
        if not (math.isfinite(v) and abs(v) <= MAX_VOLTAGE_V):
            # Beyond 1 kV is no drive of this stack (issue 22: 1e9 V was recorded as applied).
            self.counts['rejected_commands'] += 1
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.lockstep:
            current = self._t_ns()
            if (self._fault_k is not None and not self._finished()
                    and self._fault_k * self.dt_ns <= t_ns <= current):
                # An answer to a sample published in the fault: the controller is back.
                self._clear_timeout()
            if not self.started or t_ns != current or self._finished():
                self.counts['stale_commands'] += 1
                return
            if not self.params['running']:
                # Held (a runner pacing the loop to its recorder): the step waits.
                self._held_drive = v
                return
            self._lockstep_step(v)

    def _lockstep_step(self, v):
        current = self._t_ns()
        self.command = v
        self._record_applied(current, current)
        self._plant_step(v)
        self.k += 1
        self.counts['steps'] += 1
        self._last_progress = self._step_wall = _monotonic()
        self._publish_step()

    def _on_drive_info(self, msg, info):
        v = entry(msg, 'drive', 'effort')
        if not (math.isfinite(v) and abs(v) <= MAX_VOLTAGE_V):
            self.counts['rejected_commands'] += 1
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        rx = info.get('received_timestamp') or time.time_ns()
        if not self.started or t_ns not in self._pub_ns or t_ns <= self._cmd_stamp:
            # Not a sample this plant published, or older than the command in force.
            self.counts['stale_commands'] += 1
            return
        self.pending[t_ns] = (v, rx)
        self._drive_range = (min(self._drive_range[0], v), max(self._drive_range[1], v))

    def _drain_drives(self):
        # The executor serves a node's timers before its subscriptions: a drive that came
        # in with the tick would wait behind it, so the tick takes what has arrived.
        sub = self.drive_sub
        while True:
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:   # noqa: BLE001 - destroyed at shutdown: nothing to take
                return
            if taken is None:
                return
            self._drive_cb(*taken)

    def _realtime_tick(self, info: TimerInfo = None):
        """Step the plant up to the latest grid point of the wall clock (docs/performance.md).

        Grid: t_j = t0 + j/rate on the system clock, t0 the timer's first due time; the
        sample published at t_j is stamped t_j. The command in force over [t_j, t_j+1]
        is the newest drive the middleware received by t_j+1: so the drive answering the
        sample t_k is on time when received within one period, and then acts over
        [t_k, t_k+1] exactly as in lockstep (the target emulator's semantics); a later
        one is counted late, the command before it is held over that interval, and it
        takes over from the next one. A tick that runs more than a period late integrates
        every interval since the last (held command), publishes only the newest sample
        and counts the grid points it skipped (`missed_ticks`).
        """
        if not self.params['running'] or self._finished():
            return
        now = time.time_ns()
        if not self.started:
            if not self._graph_ready():
                return
            self.started = True
            due = info.expected_call_time.nanoseconds if info is not None else 0
            self._t0_ns = due if 0 < due <= now else now
            self._last_command_ns = now
            self.k = 0
            self.stamp_ns = self._t0_ns
            self._publish_step()
            return
        self._drain_drives()
        j = (now - self._t0_ns) // self.dt_ns
        d = self.params['duration_s']
        if d > 0.0:
            j = min(j, int(math.ceil(d / self.dt - 1e-9)))
        if j <= self.k:
            return
        # How long after the grid point it was due the tick ran (a period or more: missed).
        self.tick_lags.append(now - (self._t0_ns + (self.k + 1) * self.dt_ns))
        prev = self.stamp_ns
        answer = self.pending.get(prev)
        if answer is not None and answer[1] <= prev + self.dt_ns:
            self.counts['in_time_commands'] += 1
        else:
            self.counts['late_commands'] += 1
        self.counts['missed_ticks'] += j - self.k - 1
        timeout_ns = int(self.params['command_timeout_s'] * 1e9)
        safe = self.params['safe_voltage']
        while self.k < j:
            deadline = self._t0_ns + (self.k + 1) * self.dt_ns
            ready = [t for t, (_, rx) in self.pending.items() if rx <= deadline]
            if ready:
                t = max(ready)
                v, rx = self.pending[t]
                sent = self._pub_ns.get(t)
                if sent is not None:
                    self.latencies.append(rx - sent)
                self.command, self._cmd_stamp = v, t
                self._last_command_ns = rx
                self.pending = {s: e for s, e in self.pending.items() if s > t}
                if self.fault:
                    self.fault = ''
                    self.get_logger().info('drives back: leaving the safe state')
                    self._publish_diagnostics(self.stamp_ns)
            answered = self._cmd_stamp if self._cmd_stamp >= 0 else None
            if deadline - self._last_command_ns > timeout_ns:
                answered = None
                if not self.fault:
                    self.counts['timeouts'] += 1
                    self.fault = 'command timeout'
                    self.get_logger().error('no drive command within command_timeout_s: '
                                            'driving to safe_voltage')
                    self._publish_diagnostics(self.stamp_ns)
                self.command = safe
            if self.fault:
                self.counts['safe_steps'] += 1
            # The largest change of the applied command between two intervals, per
            # diagnostics message: a restart or a fault's voltage step shows here.
            self._applied_step_max = max(self._applied_step_max,
                                         abs(self.command - self._last_applied))
            self._last_applied = self.command
            start = deadline - self.dt_ns
            self._record_applied(start, answered, start == prev)
            self._plant_step(self.command)
            self.k += 1
            self.counts['steps'] += 1
        self.stamp_ns = self._t0_ns + self.k * self.dt_ns
        if self._finished():
            # The last figures of the run, whatever the diagnostics period.
            self._next_diag = -math.inf
        # A drive answering a sample older than command_timeout_s is stale: its sample's
        # publish time can go (so can every one the command in force supersedes).
        oldest = max(self._cmd_stamp, self.stamp_ns - timeout_ns)
        for t in [t for t in self._pub_ns if t < oldest]:
            del self._pub_ns[t]
        self._publish_step()

    def _publish_diagnostics(self, t_ns):
        arr = DiagnosticArray()
        ns_to_stamp(arr.header.stamp, t_ns)
        st = DiagnosticStatus(name=self.get_fully_qualified_name(), hardware_id='simulator')
        st.level = DiagnosticStatus.ERROR if self.fault else DiagnosticStatus.OK
        st.message = self.fault or 'ok'
        values = list(self.counts.items())
        p = self.plant.params
        if p.amplifier_mode == 'auto' or p.rate_dependent:
            values += [('drive_mode', self.plant.drive_mode),
                       ('handovers', self.plant.handover_count),
                       ('handover_max_step_v', repr(float(self.plant.handover_max_step_v))),
                       ('drive_f_hz', repr(float(self.plant.drive_f_hz))),
                       ('rate_f_eq_hz', repr(float(self.plant.rate_f_eq_hz)))]
        if self.lockstep:
            # Wall time since the step awaiting its drive was first published (in a fault:
            # the step that stalled), by the plant's own clock: the bag shows the watchdog's
            # reason without the recorder's arrival times.
            values.append(('stalled_s', repr(_monotonic() - self._step_wall)))
        else:
            values += [('control_rate_hz', repr(self.rate_hz)),
                       ('drive_v', repr(float(self.command))),
                       ('drive_min_v', repr(float(self._drive_range[0]))),
                       ('drive_max_v', repr(float(self._drive_range[1]))),
                       ('applied_step_max_v', repr(float(self._applied_step_max)))]
            self._applied_step_max = 0.0
            for name, data in (('latency', self.latencies), ('tick_lag', self.tick_lags)):
                a = np.array(data, dtype=float) * 1e-9
                qs = np.percentile(a, (50, 90, 99, 100)) if a.size else [math.nan] * 4
                values += [(f'{name}_{q}_s', repr(float(v)))
                           for q, v in zip(('p50', 'p90', 'p99', 'max'), qs)]
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values]
        arr.status = [st]
        self.diag_pub.publish(arr)


def _monotonic():
    return time.monotonic()


def main(args=None):
    run_node(PlantSimulator, args)


if __name__ == '__main__':
    main()
