"""Helpers for the tests that run nodes in-process with rclpy (not a test module)."""
import time


def spin_until(executor, condition, timeout_s=10.0):
    """Spin `executor` until `condition()` holds or `timeout_s` [s] passed; returns `condition()`."""
    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
    return condition()
