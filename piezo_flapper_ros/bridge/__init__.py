"""The link between the ROS graph and a real-time I/O target (docs/protocol.md).

No rclpy in any of them. protocol: the versioned UDP packet format and sequence
accounting; keys: the shared key and its file; scaling: the engineering units of the
thesis's I/O modules (Section 3.6). The bridge's side: safety (the gate between the
controller and the amplifier, the AO check) and its I/O back-ends udp and daqmx; the
ROS node that drives them is piezo_flapper_ros.nodes.hardware_bridge. The target's
side: target, an emulated target that runs the plant model in real time behind the
protocol (target_config its settings), usable without ROS; realtime: SCHED_FIFO for
either.
"""
