"""The lockstep QoS profile, and publishers and subscriptions on it without event handlers."""

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Lockstep topics: reliable (a drop would stall the loop), keep-last deep enough (1 s at
# 10 kHz) that a recorder or analyzer running behind the loop loses nothing.
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


def lockstep_publisher(node, msg_type, topic):
    """Create a reliable publisher without the default QoS-event handlers.

    Each event handler is one more entity (and one more check) in every wake-up of the
    executor; on the lockstep path SingleThreadedExecutor paid more for it than for the
    message itself (docs/performance.md).
    """
    return node.create_publisher(msg_type, topic, LOCKSTEP_QOS,
                                 event_callbacks=PublisherEventCallbacks(
                                     use_default_callbacks=False))


def lockstep_subscription(node, msg_type, topic, callback, raw=False):
    """Create a reliable subscription without the default QoS-event handlers.

    raw=True hands the callback the serialised message (bytes).
    """
    return node.create_subscription(msg_type, topic, callback, LOCKSTEP_QOS, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(
                                        use_default_callbacks=False))
