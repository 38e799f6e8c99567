"""The physics, compensator, controller, signals and metrics: numpy/scipy only, no rclpy."""
