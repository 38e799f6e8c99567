"""Control rates, the bounds on a message's stamp, and stamp <-> ns, for every layer.

No rclpy: a stamp is anything with `sec` and `nanosec` (builtin_interfaces/Time).
"""

# control_rate_hz = 0 resolves to these, in every node alike (docs/performance.md, real
# time).
LOCKSTEP_RATE_HZ = 10000.0
REALTIME_RATE_HZ = 1000.0

# A stamp this far ahead of the node's clock is refused (one bad message must not make
# every later, correct one look stale). Only until the node knows the plant's time from
# accepted stamps; then StampBound's lead applies (docs/faults.md, "Stamps ahead").
MAX_FUTURE_NS = 1_000_000_000
# Default of max_stamp_lead_s: above the lockstep plant's /clock period (1 ms), the
# reference generator's lookahead (2 steps) and a real-time sample's delivery jitter.
STAMP_LEAD_S = 0.01
# Real time: fastest the stamps' lead over their publication time may grow (1000 ppm;
# a crystal's drift is below 100 ppm), however many forged stamps try to push it.
STAMP_DRIFT = 1e-3
# Real time: how long (publication time) the largest lead is kept. Longer than a loaded
# host's publisher stalls (a 1.9 s backlog measured, docs/faults.md); a target that falls
# behind (its overruns) is followed within it.
STAMP_HORIZON_S = 2.0


def default_rate_hz(rate_hz, sim_time):
    """Return rate_hz, or for 0 the time mode's default (lockstep or real time)."""
    if rate_hz > 0.0:
        return rate_hz
    return LOCKSTEP_RATE_HZ if sim_time else REALTIME_RATE_HZ


def stamp_to_ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(msg_stamp, ns):
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), 1_000_000_000)
    return msg_stamp
