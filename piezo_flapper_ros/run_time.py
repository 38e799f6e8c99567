"""The run's time origin, as the plant's `measurement` carries it.

Every sample has a `run_time` entry (position, s): plant time since the run's first sample.
Whoever joins a running graph (a restarted node, a bag or analyzer started late) takes the
run's origin from it, so cycles and waveforms stay where the run put them. Without it (an
older bag, a peer that does not send it) the first sample seen is the origin, as before.
No rclpy: the nodes and the offline analysis share it.
"""

import math

RUN_TIME = 'run_time'


def run_origin_ns(names, position, t_ns):
    """Return the stamp (ns) of the run's first sample: t_ns minus the run_time given."""
    try:
        i = list(names).index(RUN_TIME)
        rt = float(position[i]) if len(position) == len(names) else math.nan
    except ValueError:
        rt = math.nan
    if math.isfinite(rt) and 0.0 <= rt <= t_ns * 1e-9:
        return t_ns - int(round(rt * 1e9))
    return t_ns
