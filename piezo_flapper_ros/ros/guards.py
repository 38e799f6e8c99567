"""What a node refuses and how it says so.

InputGuard (counts, rate-limited log lines, `diagnostics`), StampBound (stamps ahead of
the plant's time), StampBuffer (values waiting by stamp) and shared_clock (a second plant
on one /clock).
"""

import bisect
import collections
import math
import time

from diagnostic_msgs.msg import DiagnosticArray

from ..schema.timing import MAX_FUTURE_NS, STAMP_DRIFT, STAMP_HORIZON_S, STAMP_LEAD_S
from ..schema.topics import DIAGNOSTICS
from .diagnostics import ERROR, status_array, WARN


class StampBound:
    """Refuse stamps ahead of what this node knows of the plant's time.

    Lockstep (simulated time): the plant owns /clock and publishes it with its samples,
    so a stamp may lead the node's clock by at most ``lead_ns`` (its /clock period, the
    lookahead). Real time: the bridge stamps on the target's clock, which drifts from the
    host's, so the bound is not the host clock but the lead of a stamp over the time its
    message was published (the middleware's source timestamp, the publisher's own clock):
    the largest lead of the accepted samples published in the last ``horizon_s``, each
    taken in no faster than STAMP_DRIFT allows, plus ``lead_ns``. A forger can push that
    reference at 1 ms per second at most, and a forgery more than ``lead_ns`` ahead is
    refused at once. A horizon in time, not in samples: a stalled publisher's backlog
    (every sample late, a lower lead) must not push the true lead out of it, or every
    sample after the catch-up would be refused (issue 22's 64-sample window did). In real
    time before the first accepted stamp, and for a message without a publication time
    (handed over in process), the node's clock + MAX_FUTURE_NS holds (a restarted node,
    a target that drifted during a long run). Over the first ``horizon_s`` of publication
    time a stamp within ``lead_ns`` of the node's clock passes too, and its lead is taken
    in without the drift limit: a start on a loaded host publishes its first samples late,
    with a lead too low to be the plant's, and a bound that low refuses every on-time
    sample after it for good.
    """

    def __init__(self, node, sim_time, lead_s=STAMP_LEAD_S, horizon_s=STAMP_HORIZON_S):
        self.node = node
        self.sim_time = sim_time
        self.lead_ns = int(round(lead_s * 1e9))
        self.horizon_ns = int(round(horizon_s * 1e9))
        # (publication ns, lead ns), leads strictly falling: the first is the largest.
        self.leads = collections.deque()
        self.last_src = None
        self.clock_max = 0
        self.learn_until = None     # publication ns up to which the lead is being learnt

    def excess(self, t_ns, src_ns=None):
        """Return how far (ns) t_ns is beyond the bound: > 0 means refuse it."""
        now = self.node.get_clock().now().nanoseconds
        if self.sim_time:
            # From the first message on: before the first /clock the clock reads 0, where
            # a run starts, and the plant sends /clock with every re-sent step (a node
            # that joins late). The latest time the clock showed, not the clock now: a
            # second plant on the same /clock (a misconfiguration, named in the log)
            # drags it back and forth, and must not make our own samples look early.
            self.clock_max = max(self.clock_max, now)
            return t_ns - (self.clock_max + self.lead_ns)
        if not src_ns or not self.leads:
            # No publication time (a message handed over in process): the clock's bound.
            return t_ns - (now + MAX_FUTURE_NS)
        lead = (t_ns - src_ns) - (self.leads[0][1] + self.lead_ns)
        if self.last_src < self.learn_until:
            return min(lead, t_ns - (now + self.lead_ns))
        return lead

    def observe(self, t_ns, src_ns=None):
        """Take an accepted stamp as the plant's time (real time: its lead, rate-limited)."""
        if self.sim_time or not src_ns:
            return
        src = src_ns
        lead = t_ns - src
        leads = self.leads
        now = self.node.get_clock().now().nanoseconds
        if not leads:
            self.learn_until = src + self.horizon_ns
        elif self.last_src >= self.learn_until or t_ns > now + self.lead_ns:
            grow = STAMP_DRIFT * max(0, src - self.last_src)
            lead = min(lead, leads[0][1] + int(grow))
        while leads and leads[-1][1] <= lead:
            leads.pop()
        leads.append((src, lead))
        # Aged by publication time, never past this node's clock: a forged publication
        # time ahead must not push the true lead out of the horizon.
        edge = min(src, now) - self.horizon_ns
        while leads[0][0] < edge and len(leads) > 1:
            leads.popleft()
        self.last_src = src if self.last_src is None else max(self.last_src, src)


class StampBuffer:
    """Values by stamp (int ns) waiting to be paired: O(log n) to add, at most ``size``.

    Stamps mostly come in order, so the sorted key list grows at its end. Full, it drops
    its oldest entry (a step that can no longer complete) and counts it.
    """

    def __init__(self, size=1024):
        self.size = size
        self.values = {}
        self.keys = []
        self.dropped = 0

    def __contains__(self, t_ns):
        return t_ns in self.values

    def __len__(self):
        return len(self.keys)

    def get(self, t_ns, default=None):
        return self.values.get(t_ns, default)

    def put(self, t_ns, value):
        """Hold value for t_ns; return True when the oldest entry was dropped for it."""
        dropped = False
        if t_ns not in self.values:
            if len(self.keys) >= self.size:
                del self.values[self.keys.pop(0)]
                self.dropped += 1
                dropped = True
            if not self.keys or t_ns > self.keys[-1]:
                self.keys.append(t_ns)
            else:
                bisect.insort(self.keys, t_ns)
        self.values[t_ns] = value
        return dropped

    def count_before(self, t_ns):
        """Return how many stamps below t_ns are held."""
        return bisect.bisect_left(self.keys, t_ns)

    def drop_through(self, t_ns):
        """Remove every stamp at or before t_ns."""
        n = bisect.bisect_right(self.keys, t_ns)
        for k in self.keys[:n]:
            del self.values[k]
        del self.keys[:n]

    def clear(self):
        self.values.clear()
        self.keys.clear()


def shared_clock(node, prefix=''):
    """Return why this node's clock topic is not one plant's ('' when it is).

    Two plants on one clock topic interleave two plant times: each actuator's nodes then
    refuse their own samples as stamped in the future (issue 21). The plant counts itself.
    """
    topic = node.resolve_topic_name('/clock')
    n = node.count_publishers(topic)
    if n <= 1:
        return ''
    return (f'{prefix}{n} publishers on {topic}: a second actuator shares this clock; '
            'start every node of each actuator with -r /clock:=<namespace>/clock')


class InputGuard:
    """Count what a node refuses, by kind, and log each kind at most every few seconds."""

    def __init__(self, node, log_period_s=5.0, diagnostics=False):
        self.node = node
        self.counts = {}
        self._last_log = {}
        self._period = log_period_s
        self.fault = ''
        self.diag_pub = None
        if diagnostics:
            # Each logged refusal also goes on `diagnostics` (WARN, every count so far),
            # a fault (fail()) as ERROR: what a monitor of the graph sees, not a log.
            self.diag_pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)

    def reject(self, kind, detail=''):
        self.counts[kind] = self.counts.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last_log.get(kind, -math.inf) >= self._period:
            self._last_log[kind] = now
            # A callable detail costs only when logged (e.g. a graph query).
            detail = detail() if callable(detail) else detail
            more = f': {detail}' if detail else ''
            line = f'refused input ({kind}, {self.counts[kind]} so far){more}'
            self.node.get_logger().warning(line)
            self.publish_diagnostics(line)

    def fail(self, kind, message):
        """Count kind and raise (or repeat, rate-limited) a fault on diagnostics (ERROR)."""
        # Logged and published as reject() is (rate-limited), at ERROR while it lasts.
        self.fault = message
        self.reject(kind, message)

    def clear_fault(self):
        if self.fault:
            self.fault = ''
            self.publish_diagnostics('inputs accepted again')

    def publish_diagnostics(self, message):
        if self.diag_pub is None:
            return
        arr = status_array(self.node.get_clock().now().nanoseconds,
                           self.node.get_fully_qualified_name(),
                           ERROR if self.fault else WARN, self.fault or message,
                           sorted(self.counts.items()))
        self.diag_pub.publish(arr)

    def count(self, kind):
        """Count an input dropped as expected (not a fault): no log line."""
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def stamp(self, t_ns, last_ns, bound=None, src_ns=None):
        """Return True when t_ns may follow last_ns; count and refuse otherwise.

        With a StampBound, a stamp ahead of the plant's time as the node knows it is
        refused (``src_ns``: when the message was published, real time); without one, a
        stamp more than MAX_FUTURE_NS ahead of the node's clock.
        """
        if last_ns is not None and t_ns <= last_ns:
            self.reject('stamp_not_after_last')
            return False
        # Before the first /clock a simulated clock reads 0, which is also where a run
        # starts: the bound holds from the first message on.
        if bound is not None:
            ahead = bound.excess(t_ns, src_ns)
        else:
            ahead = t_ns - (self.node.get_clock().now().nanoseconds + MAX_FUTURE_NS)
        if ahead > 0:
            now = self.node.get_clock().now().nanoseconds
            self.reject('stamp_in_future', lambda: f'{t_ns * 1e-9:.6f} s, {ahead * 1e-6:.3f} '
                        f'ms beyond the plant time known (clock {now * 1e-9:.6f} s)'
                        + shared_clock(self.node, '; '))
            return False
        return True

    def value(self, x, limit, kind):
        """Return x when finite and within +-limit, else count it and return nan."""
        if not math.isfinite(x):
            self.reject(f'{kind}_missing_or_non_finite')
            return math.nan
        if abs(x) > limit:
            self.reject(f'{kind}_out_of_range', f'{x!r}')
            return math.nan
        return x
