"""JointState messages as the loop's nodes build and read them (named entries, SI units)."""

import math

from sensor_msgs.msg import JointState

from ..schema.run_time import RUN_TIME, run_origin_ns as _run_origin_ns
from ..schema.timing import ns_to_stamp


def joint_state(ns, names, position=(), effort=()):
    """Build a stamped JointState with one named entry per signal (metres / volts)."""
    m = JointState()
    ns_to_stamp(m.header.stamp, ns)
    m.name = list(names)
    m.position = [float(x) for x in position]
    m.effort = [float(x) for x in effort]
    return m


def entry(msg, name, field):
    """Return msg.<field>[index of name], or nan when absent or malformed."""
    try:
        i = msg.name.index(name)
        values = getattr(msg, field)
        if len(values) != len(msg.name):
            return math.nan
        return float(values[i])
    except (ValueError, IndexError):
        return math.nan


def run_origin_ns(msg, t_ns, sim_time):
    """Return the stamp (ns) of the run's first sample, as the measurement msg tells it.

    Simulated time counts from 0 with the run; on the wall clock the sample's `run_time`
    entry gives it (bag.reader.run_origin_ns), else t_ns itself is the origin.
    """
    return 0 if sim_time else _run_origin_ns(t_ns, entry(msg, RUN_TIME, 'position'))
