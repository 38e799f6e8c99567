"""What counts as a signal of this actuator at all: beyond these, a value is refused.

The stroke is tens of um and the amplifier's output -20...+150 V (Section 3.6), so a
value past these bounds is not data and is never passed on. One home for the nodes'
input guards (ros/guards.py), the bridge's drive check and the offline analysis.
"""

MAX_DISPLACEMENT_M = 1e-3
MAX_VOLTAGE_V = 1e3
