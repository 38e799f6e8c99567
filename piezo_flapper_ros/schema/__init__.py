"""The package's schema, without ROS: what every layer agrees on, importing no rclpy.

Parameter definitions (`params.Param`) and the one value checker, each executable's
parameter specs and their `*_from(values)` builders (one module per executable, named
after it), topic and JointState entry names, control rates and stamp helpers, and the
parameter-file reader. The nodes declare these specs through ros/parameters.py; core/,
bag/, runner/ and the tools read them here without a ROS context.
"""
