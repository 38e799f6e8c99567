"""piezo_flapper_ros: ROS 2 control of a piezo-driven servovalve flapper (Temeltürk 2018)."""

__version__ = '0.1.0'
