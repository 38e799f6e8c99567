"""The ROS 2 nodes: thin wrappers that declare parameters, wire topics and call the core."""
