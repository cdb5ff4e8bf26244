"""ROS-free reading of message fields, shared by the nodes (rclpy messages) and replay (rosbags messages).

Both kinds carry the same field names, so these helpers take either. Each raises `MessageError`
(a ValueError) naming what is wrong, which a node turns into a throttled warning.
"""
from __future__ import annotations

import math
from typing import Any

NS_PER_S = 1_000_000_000
#: Stamps further apart than this [ns] are a clock jump (a restarted sim or bag, a bogus stamp), not
#: reordering: stream order restarts at the new stamp instead of rejecting everything older than it.
CLOCK_JUMP_NS = NS_PER_S


class MessageError(ValueError):
    """A message whose content cannot be used."""


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec) of builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return sec, nanosec


def clock_jumped(ns: int, last_ns: int | None) -> bool:
    """Whether stamp `ns` is more than `CLOCK_JUMP_NS` away from the previous stamp `last_ns` (None: first)."""
    return last_ns is not None and abs(ns - last_ns) > CLOCK_JUMP_NS


def header_time(msg: Any) -> float:
    """The message's header stamp [s]; raises MessageError for a zero or negative stamp."""
    ns = stamp_to_ns(msg.header.stamp)
    if ns <= 0:
        raise MessageError(f'header stamp {ns} ns is not positive')
    return ns / NS_PER_S


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise MessageError(f'{name} is not finite: {values}')


def has_angular_velocity(msg: Any) -> bool:
    """Whether a sensor_msgs/Imu carries an angular velocity: the message's own convention for "none"
    is angular_velocity_covariance[0] = -1."""
    return float(msg.angular_velocity_covariance[0]) != -1.0


def imu_yaw_rate(msg: Any) -> float:
    """angular_velocity.z [rad/s] of a sensor_msgs/Imu; a MessageError when the IMU says it has none
    (`has_angular_velocity`) or it is not finite."""
    if not has_angular_velocity(msg):
        raise MessageError('angular_velocity_covariance[0] is -1: the IMU provides no angular velocity')
    rate = float(msg.angular_velocity.z)
    _finite('angular_velocity.z', rate)
    return rate


def odom_velocity(msg: Any) -> tuple[float, float]:
    """(twist.linear.x [m/s], twist.angular.z [rad/s]) of a nav_msgs/Odometry: the actual v, w."""
    v, w = float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)
    _finite('twist (linear.x, angular.z)', v, w)
    return v, w


def point_xy(msg: Any) -> tuple[float, float]:
    """(point.x, point.y) of a geometry_msgs/PointStamped."""
    x, y = float(msg.point.x), float(msg.point.y)
    _finite('point (x, y)', x, y)
    return x, y
