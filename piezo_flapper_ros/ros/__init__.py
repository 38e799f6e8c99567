"""Adapters between the package and rclpy (the executor nodes spin in)."""
