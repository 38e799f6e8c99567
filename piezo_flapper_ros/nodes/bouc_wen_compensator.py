"""bouc_wen_compensator: inverse Bouc-Wen feedforward voltage for each displacement reference.

Subscribes `reference` (position, m), publishes `feedforward` stamped like the reference:
position = the displacement it inverted (m), effort = the voltage (V). The model's state
carries over a live parameter change, so retuning A, B, C or d does not jump the output;
a change that breaks invertibility (d > 2AB/(B+C)) is refused with that reason.
"""


import math

from rclpy.node import Node
from sensor_msgs.msg import JointState

from .common import (entry, InputGuard, joint_state, lockstep_publisher, lockstep_subscription,
                     MAX_DISPLACEMENT_M, Param, ParameterSet, run_node, stamp_to_ns)
from .plant_simulator import MODEL_SPECS
from ..core.bouc_wen import BoucWenParams
from ..core.compensator import InverseBoucWen
from ..core.plant import PlantParams

_P = PlantParams()
_MODEL = {s.name: s for s in MODEL_SPECS}

SPECS = [_MODEL[n] for n in ('bouc_wen_A', 'bouc_wen_B', 'bouc_wen_C', 'bouc_wen_d',
                             'bouc_wen_n', 'v_min', 'v_max')] + [
    Param('stroke_gain', _P.stroke_gain, 'Flapper-point metres per metre of free stroke '
          '(coupling x lever)', 'm/m', 'Section 3.5.2 x Table 13: 0.685 x 0.8', min=1e-3,
          max=10.0),
]


def compensator_params(values):
    return BoucWenParams(values['bouc_wen_A'], values['bouc_wen_B'], values['bouc_wen_C'],
                         values['bouc_wen_d'], values['bouc_wen_n'])


class BoucWenCompensator(Node):

    def __init__(self, **kwargs):
        super().__init__('bouc_wen_compensator', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        v = self.params.values
        self.inverse = InverseBoucWen(compensator_params(v), v['stroke_gain'], v['v_min'],
                                      v['v_max'])
        self.last_ns = None
        self.sent = {}          # stamp ns -> feedforward message, the last few
        self.guard = InputGuard(self)
        self.pub = lockstep_publisher(self, JointState, 'feedforward')
        lockstep_subscription(self, JointState, 'reference', self._on_reference)

    def _validate(self, merged):
        if merged['v_min'] >= merged['v_max']:
            return f'v_min must be below v_max (got {merged["v_min"]} >= {merged["v_max"]})'
        return compensator_params(merged).invertibility_problem()

    def _apply(self, changed):
        v = self.params.values
        self.inverse.set_params(compensator_params(v))
        self.inverse.stroke_gain = v['stroke_gain']
        self.inverse.v_min, self.inverse.v_max = v['v_min'], v['v_max']

    def _on_reference(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if t_ns in self.sent:
            # A re-sent step (the plant re-sends a stalled one and the reference generator
            # follows): answer it again, e.g. for a controller that matched us late.
            self.pub.publish(self.sent[t_ns])
            return
        if not self.guard.stamp(t_ns, self.last_ns):
            return
        volt = entry(msg, 'reference', 'effort')
        disp = entry(msg, 'reference', 'position')
        if math.isfinite(volt):
            if math.isfinite(disp):
                self.guard.reject('reference_needs_exactly_one_of_position_effort')
            return      # a voltage reference (open loop): nothing to invert
        y = self.guard.value(disp, MAX_DISPLACEMENT_M, 'reference')
        if not math.isfinite(y):
            return      # refused whole; the real reference for this step still counts
        v = self.inverse.step(y)
        self.last_ns = t_ns
        msg = joint_state(t_ns, ('feedforward',), (y,), (v,))
        self.sent[t_ns] = msg
        if len(self.sent) > 16:       # more than any lookahead: the oldest can go
            del self.sent[min(self.sent)]
        self.pub.publish(msg)


def main(args=None):
    run_node(BoucWenCompensator, args)


if __name__ == '__main__':
    main()
