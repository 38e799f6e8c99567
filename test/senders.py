"""Messages of a topic by the publisher that sent them (test helper, not a test module).

A node SIGKILLed and the one started in its place are two publishers of its topics: which
message is whose is then in the run's own record (the publisher GID of each message),
whatever gaps or lags the host's load made.
"""

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from piezo_flapper_ros.nodes.common import lockstep_subscription, stamp_to_ns


class BySender:
    """JointState messages of `topic`, serialised until read, keyed by publisher GID."""

    def __init__(self, client, topic):
        self.raw = {}       # gid -> [serialised message], in arrival order
        self.sub = lockstep_subscription(client.node, JointState, topic, self._on, raw=True)

    def _on(self, data, info):
        gid = info.get('publisher_gid') or {}
        self.raw.setdefault(bytes(gid.get('data', b'')), []).append(data)

    def matched(self):
        return self.sub.get_publisher_count() > 0

    def senders(self):
        """[{stamp ns: effort[0]}] per publisher, in the order of their first stamp."""
        out = []
        for chunks in self.raw.values():
            msgs = [deserialize_message(c, JointState) for c in chunks]
            out.append({stamp_to_ns(m.header.stamp): m.effort[0] for m in msgs})
        return sorted(out, key=min)
