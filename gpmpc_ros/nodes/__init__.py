"""Thin rclpy nodes around the core: perception, gyro, controller, simulated robot."""
