"""The link between the ROS graph and a real-time I/O target (docs/protocol.md).

protocol: the versioned UDP packet format, sequence accounting and the engineering-unit
scaling of the thesis's I/O modules (Section 3.6). target: an emulated target that runs
the plant model in real time behind that protocol, usable without ROS. The ROS side is
piezo_flapper_ros.nodes.hardware_bridge.
"""
