"""gyro_node: integrates the Kobuki gyro's yaw rate into the heading θ of the paper's state."""
from __future__ import annotations

from typing import Any

import math

from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from gpmpc_ros.io.messages import MessageError, header_time, imu_yaw_rate
from gpmpc_ros.io.parameters import GYRO
from gpmpc_ros.nodes.common import SENSOR_QOS, STATE_PUB_QOS, WARN_PERIOD_S, GpmpcNode, run
from gpmpc_ros.robot.heading import HeadingIntegrator, StillPeriodError


class GyroNode(GpmpcNode):
    """Subscribes `imu` (sensor_msgs/Imu); publishes `gpmpc/heading` (Vector3Stamped, z = θ [rad])."""

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('gyro_node', **kwargs)
        initial, still, still_rate, self._report_calibration = (
            self.declare(GYRO[name]) for name in ('initial_heading', 'bias_duration', 'max_still_rate',
                                                  'report_calibration'))
        self._integrator = HeadingIntegrator(initial_heading=initial, bias_duration_s=still,
                                             max_still_rate=still_rate)
        self._pub = self.create_publisher(Vector3Stamped, 'gpmpc/heading', STATE_PUB_QOS)
        self.create_subscription(Imu, 'imu', self._on_imu, SENSOR_QOS)
        self.create_service(Trigger, 'gpmpc/reset_heading', self._on_reset)

    def _on_imu(self, msg: Imu) -> None:
        try:
            heading = self._integrator.update(header_time(msg), imu_yaw_rate(msg))
        except StillPeriodError as exc:   # a sample of the still period all the same
            self.get_logger().warning(f'gyro bias not estimated: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            heading = None
        except MessageError as exc:
            self.get_logger().warning(f'imu skipped: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            return
        if heading is None and not self._report_calibration:
            return
        out = Vector3Stamped()
        out.header = msg.header
        out.vector.z = math.nan if heading is None else heading
        self._pub.publish(out)

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._integrator.reset()
        response.success = True
        response.message = (f'heading reset to {self._integrator.initial_heading:.4f} rad '
                            f'(gyro bias {self._integrator.bias:.6f} rad/s kept)')
        self.get_logger().info(response.message)
        return response


def main(args: list[str] | None = None) -> int:
    """Console script `gyro_node`."""
    return run(GyroNode, args)
