"""Raw JointState subscriptions: the callback reads the CDR (schema/cdr.py), not rclpy.

A raw subscription hands its callback the serialised message; `decoding` wraps a node's
handler so that it gets a Sample (header.stamp, name, position, effort) decoded by the
package's codec, big-endian CDR by rclpy, and malformed bytes refused.
"""

from ..schema.cdr import decode, fast_reader


def decoding(on_message, reject, with_info=False):
    """Return a raw subscription's callback handing `on_message` a decoded Sample.

    The handlers read header.stamp, name, position and effort, which a Sample has.
    Big-endian CDR (no rmw here writes it) goes through rclpy's deserialisation; bytes
    that are no JointState are refused through `reject('malformed_message')`, as any
    malformed input is. with_info: the callback takes (message, MessageInfo), as
    rclpy's does.
    """
    reader = None

    def sample(data):
        nonlocal reader
        msg = reader.read(data) if reader is not None else None
        if msg is not None:
            return msg
        try:
            msg = decode(data)
        except ValueError:
            reject('malformed_message')
            return None
        if msg is None:
            from rclpy.serialization import deserialize_message
            from sensor_msgs.msg import JointState
            return deserialize_message(data, JointState)
        # The next message of this layout, as `build` writes it, is read fast; any other
        # (a frame_id, a velocity, rclpy's unzeroed padding) comes here again.
        reader = fast_reader(msg)
        return msg

    if with_info:
        def on_raw_info(data, info):
            msg = sample(data)
            if msg is not None:
                on_message(msg, info)
        return on_raw_info

    def on_raw(data):
        msg = sample(data)
        if msg is not None:
            on_message(msg)
    return on_raw
