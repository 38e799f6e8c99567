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

import math

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState

from ..core.limits import MAX_VOLTAGE_V
from ..core.plant import Plant
from ..ros.diagnostics import ERROR, OK, status_array
from ..ros.messages import entry, joint_state
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.plant_steppers import LockstepStepper, RealtimeStepper
from ..ros.qos import lockstep_publisher
from ..schema.cdr import build
from ..schema.plant_simulator import (changes_plant, control_rate, MODEL_SPECS,
                                      plant_params_from, RUN_SPECS)
from ..schema.topics import (APPLIED_DRIVE, APPLIED_NAMES, DIAGNOSTICS, MEASUREMENT,
                             MEASUREMENT_NAMES)


class PlantSimulator(Node):

    def __init__(self, **kwargs):
        super().__init__('plant_simulator', **kwargs)
        self.params = ParameterSet(self, MODEL_SPECS + RUN_SPECS, self._validate, self._apply)
        self.plant = Plant(plant_params_from(self.params.values))
        self.rate_hz = control_rate(self.params.values)
        self.dt = 1.0 / self.rate_hz
        self.dt_ns = int(round(self.dt * 1e9))
        self.k = 0
        self.command = 0.0
        self.counts = {'steps': 0, 'late_commands': 0, 'stale_commands': 0,
                       'rejected_commands': 0, 'republished': 0, 'timeouts': 0,
                       'safe_steps': 0}
        self.started = False
        self.fault = ''
        self.t0_ns = 0               # stamp of the run's first sample
        self.next_diag = 0.0
        self._handover_pending = False
        self._applied = []           # applied_drive messages, sent after the sample
        lockstep = self.params['time_mode'] == 'lockstep'
        self.stepper = (LockstepStepper if lockstep else RealtimeStepper)(self)
        self.meas_pub = lockstep_publisher(self, JointState, MEASUREMENT)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        self.applied_pub = (lockstep_publisher(self, JointState, APPLIED_DRIVE)
                            if self.params['publish_applied'] else None)
        self.stepper.attach()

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
        if changes_plant(changed):
            self.plant.set_params(plant_params_from(self.params.values))

    # -- what both steppers use -------------------------------------------------------
    def publish_step(self, force_clock=False):
        """Publish the current step's sample (the stepper's /clock or publish time first)."""
        t_ns = self.stepper.t_ns()
        self.stepper.before_sample(t_ns, force_clock)
        o = self.plant.output
        # charge_drive: 1 while the stack is on charge drive (the adaptive compensator
        # keeps one estimate per drive and needs the drive of each sample, in step).
        charge = 1.0 if self.plant.drive_mode == 'charge' else 0.0
        # CDR bytes, no JointState built per step (ros/joint_state.py).
        self.meas_pub.publish(build(t_ns, MEASUREMENT_NAMES,
                                    (o.strain_gauge, o.laser, charge,
                                     (t_ns - self.t0_ns) * 1e-9),
                                    (o.v_piezo,) * 4).cdr)
        for m in self._applied:
            self.applied_pub.publish(m)
        self._applied.clear()
        if self._handover_pending:
            self._handover_pending = False
            self.publish_diagnostics(t_ns)
        if self.k * self.dt >= self.next_diag:
            self.next_diag = max(self.next_diag, 0.0) + self.params['diagnostics_period_s']
            self.publish_diagnostics(t_ns)

    def graph_ready(self):
        return self.meas_pub.get_subscription_count() >= self.params['min_subscribers']

    def finished(self):
        d = self.params['duration_s']
        return d > 0.0 and self.k * self.dt >= d - 1e-12

    def record_applied(self, t_ns, answered_ns, published=True):
        # What the amplifier got over [t_ns, t_ns + dt): the bag then shows each late or
        # safe interval, which the counts in `diagnostics` only sum up. Sent after the
        # step's sample (publish_step), so the record never delays the loop's deadline.
        if self.applied_pub is None:
            return
        age = math.nan if answered_ns is None else (t_ns - answered_ns) * 1e-9
        self._applied.append(joint_state(t_ns, APPLIED_NAMES, (age, float(published)),
                                         (self.command, math.nan)))

    def plant_step(self, v):
        n = self.plant.handover_count
        self.plant.step(v, self.dt)
        if self.plant.handover_count != n:
            # A hand-over goes into the bag at once, not at the next diagnostics period.
            self.get_logger().info(
                f'amplifier hand-over to {self.plant.drive_mode} drive at '
                f'{self.stepper.t_ns() * 1e-9:.4f} s (drive frequency '
                f'{self.plant.drive_f_hz:.2f} Hz)')
            self._handover_pending = True

    def refuse(self, kind):
        # Bytes on `drive` that are no JointState: a command refused, as an out-of-range one.
        self.counts['rejected_commands'] += 1

    def drive_value(self, msg):
        """Return the drive (V) msg commands, or None (counted) when it is none at all."""
        v = entry(msg, 'drive', 'effort')
        if not (math.isfinite(v) and abs(v) <= MAX_VOLTAGE_V):
            # Beyond 1 kV is no drive of this stack (issue 22: 1e9 V was recorded as applied).
            self.counts['rejected_commands'] += 1
            return None
        return v

    def publish_diagnostics(self, t_ns):
        values = list(self.counts.items())
        p = self.plant.params
        if p.amplifier_mode == 'auto' or p.rate_dependent:
            values += [('drive_mode', self.plant.drive_mode),
                       ('handovers', self.plant.handover_count),
                       ('handover_max_step_v', repr(float(self.plant.handover_max_step_v))),
                       ('drive_f_hz', repr(float(self.plant.drive_f_hz))),
                       ('rate_f_eq_hz', repr(float(self.plant.rate_f_eq_hz)))]
        values += self.stepper.diagnostic_values()
        self.diag_pub.publish(status_array(
            t_ns, self.get_fully_qualified_name(), ERROR if self.fault else OK,
            self.fault or 'ok', values, hardware_id='simulator'))


def main(args=None):
    run_node(PlantSimulator, args)


if __name__ == '__main__':
    main()
