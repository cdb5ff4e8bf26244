"""gyro_node: integrates the Kobuki gyro's yaw rate into the heading θ of the paper's state."""
from __future__ import annotations

from typing import Any

import math

from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from gpmpc_ros.io.messages import MessageError, header_time, imu_yaw_rate
from gpmpc_ros.nodes.common import SENSOR_QOS, STATE_PUB_QOS, WARN_PERIOD_S, GpmpcNode, described, float_param, run
from gpmpc_ros.nodes.heading import MAX_STILL_RATE, HeadingIntegrator, StillPeriodError


class GyroNode(GpmpcNode):
    """Subscribes `imu` (sensor_msgs/Imu); publishes `gpmpc/heading` (Vector3Stamped, z = θ [rad])."""

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('gyro_node', **kwargs)
        initial = self.declare_parameter(
            'initial_heading', 0.0,
            float_param('heading θ at the first IMU sample [rad]; -π/6 for the paper experiment',
                        -2.0 * math.pi, 2.0 * math.pi, read_only=True)).value
        still = self.declare_parameter(
            'bias_duration', 1.0,
            float_param('initial still period over which the gyro bias is averaged [s]; no heading '
                        'is published before it ends', 0.0, 60.0, read_only=True)).value
        still_rate = self.declare_parameter(
            'max_still_rate', MAX_STILL_RATE,
            float_param('largest |mean| and spread (std) of the still period\'s yaw rates [rad/s]; a period '
                        'beyond it (the robot moved) is refused with a warning and starts again (a Kobuki '
                        'gyro\'s bias is ~0.01 rad/s)', 0.001, 1.0, read_only=True)).value
        self._report_calibration = self.declare_parameter(
            'report_calibration', False,
            described('publish z = NaN for each IMU sample of the still period instead of nothing, so that a '
                      'lock-step controller (wait_for_stamps) waits for every frame\'s heading', read_only=True)).value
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
