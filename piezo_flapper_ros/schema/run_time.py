"""The run's time origin, as the plant's `measurement` carries it.

Every sample has a `run_time` entry (position, s): plant time since the run's first sample.
Whoever joins a running graph (a restarted node, a bag or analyzer started late) takes the
run's origin from it, so cycles and waveforms stay where the run put them. Without it (an
older bag, a peer that does not send it) the first sample seen is the origin, as before.
No rclpy: the nodes and the offline analysis share it.
"""

import math

RUN_TIME = 'run_time'


def run_origin_ns(t_ns, run_time_s):
    """Return the stamp (ns) of the run's first sample: t_ns less its run_time, else t_ns."""
    if math.isfinite(run_time_s) and 0.0 <= run_time_s <= t_ns * 1e-9:
        return t_ns - int(round(run_time_s * 1e9))
    return t_ns
