"""What a run recorded, read without wall-clock bounds (test helpers, not a test module).

A node SIGKILLed and the one started in its place are two publishers of its topics: which
message is whose is then in the run's own record (the publisher GID of each message),
whatever gaps or lags the host's load made. And a topic has delivered what it will once
it has gone quiet after the run.
"""

import time

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from piezo_flapper_ros.ros.qos import lockstep_subscription
from piezo_flapper_ros.schema.timing import stamp_to_ns


class BySender:
    """JointState messages of `topic`, serialised until read, keyed by publisher GID."""

    def __init__(self, client, topic):
        self.raw = {}       # gid -> [serialised message], in arrival order
        self.first_seq = {}     # gid -> the writer's sequence number of its first one here
        self.sub = lockstep_subscription(client.node, JointState, topic, self._on, raw=True)

    def _on(self, data, info):
        gid = bytes((info.get('publisher_gid') or {}).get('data', b''))
        self.first_seq.setdefault(gid, info.get('publication_sequence_number'))
        self.raw.setdefault(gid, []).append(data)

    def got_first(self):
        """Return, per sender as senders() orders them, whether its first message came.

        A writer that published before this reader matched it (volatile) delivered its
        later messages only: a restarted node's first messages may be missing here.
        """
        order = sorted(self.raw, key=lambda g: min(
            stamp_to_ns(deserialize_message(c, JointState).header.stamp)
            for c in self.raw[g]))
        return [self.first_seq[g] in (1, None) for g in order]

    def matched(self):
        return self.sub.get_publisher_count() > 0

    def senders(self):
        """[{stamp ns: effort[0]}] per publisher, in the order of their first stamp."""
        out = []
        for chunks in self.raw.values():
            msgs = [deserialize_message(c, JointState) for c in chunks]
            out.append({stamp_to_ns(m.header.stamp): m.effort[0] for m in msgs})
        return sorted(out, key=min)


def spin_until_quiet(client, count, quiet_s=2.0, deadline_s=60.0):
    """Spin until count() has not changed for quiet_s (at most deadline_s).

    After a run has stopped nothing new is published: what is still in flight has come
    once the topic is quiet, however late a loaded host delivers it.
    """
    seen = [None, time.monotonic()]

    def quiet():
        n = count()
        if n != seen[0]:
            seen[:] = [n, time.monotonic()]
        return time.monotonic() - seen[1] >= quiet_s
    client.spin_until(quiet, deadline_s)
