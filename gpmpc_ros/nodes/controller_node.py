"""controller_node: one GPMPC step per feature message, with a watchdog that stops the base."""
from __future__ import annotations

from typing import Any

from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from gpmpc_ros.core.controller import KINDS, Controller, ControllerConfig
from gpmpc_ros.io.messages import MessageError, odom_velocity, point_xy, stamp_to_ns
from gpmpc_ros.nodes.common import (COMMAND_QOS, LATEST_QOS, STATE_QOS, WARN_PERIOD_S, check_choice, float_param,
                                    int_param, run, described)
from gpmpc_ros.nodes.servo import Command, Servo, prediction_bands

SCENARIOS = ('experiment', 'table1')


class ControllerNode(Node):
    """Subscribes `gpmpc/feature`, `gpmpc/heading`, `odom`; publishes `cmd_vel` and what the controller predicts.

    Also publishes `gpmpc/command` (TwistStamped: each command that answers a feature, with that
    feature's header, i.e. the image stamp; watchdog stops go to `cmd_vel` only),
    `gpmpc/prediction` (Float64MultiArray, layout band × step × state; band = mean, lower, upper of the
    95 % interval) and `diagnostics` (DiagnosticArray).
    """

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('controller_node', **kwargs)
        scenario = check_choice('scenario', self.declare_parameter(
            'scenario', 'experiment', described('paper parameter set', choices=SCENARIOS)).value, SCENARIOS)
        kind = check_choice('kind', self.declare_parameter(
            'kind', 'gpmpc', described('controller: GPMPC, nominal-only T-MPC or quadratic-terminal Q-GPMPC',
                                        choices=KINDS)).value, KINDS)
        y_c = self.declare_parameter(
            'y_c', 0.2, float_param('feature height above the optical axis [m]', 0.01, 5.0, read_only=True)).value
        horizon = self.declare_parameter(
            'horizon', 20, int_param('prediction horizon M [steps]', 1, 200, read_only=True)).value
        iterations = self.declare_parameter(
            'iterations', 2, int_param('iLQR iterations C per step', 1, 50, read_only=True)).value
        timeout = self.declare_parameter(
            'timeout', 0.25, float_param('maximum age of feature, heading and odometry before the '
                                         'command is zeroed [s]', 0.01, 5.0, read_only=True)).value
        deadline = self.declare_parameter(
            'deadline', 0.0, float_param('maximum solve time, slower steps publish zero [s]; 0 = none',
                                         0.0, 1.0, read_only=True)).value
        watchdog = self.declare_parameter(
            'watchdog_period', 0.05, float_param('period of the stale-input check [s]', 0.005, 1.0,
                                                 read_only=True)).value
        diagnostics = self.declare_parameter(
            'diagnostics_period', 1.0, float_param('period of the diagnostics message [s]', 0.05, 60.0,
                                                   read_only=True)).value
        self._gp_file = self.declare_parameter(
            'gp_file', '', described('learned GP (npz): loaded at start if it exists, saved on shutdown; '
                                      'empty = start fresh, save nothing')).value
        make = ControllerConfig.experiment if scenario == 'experiment' else ControllerConfig.table1
        config = make(kind, y_c=y_c, horizon=horizon, iterations=iterations)
        self._servo = Servo(self._make_controller(config), timeout_s=timeout, deadline_s=deadline)
        self._cmd_pub = self.create_publisher(Twist, 'cmd_vel', COMMAND_QOS)
        self._stamped_pub = self.create_publisher(TwistStamped, 'gpmpc/command', STATE_QOS)
        self._prediction_pub = self.create_publisher(Float64MultiArray, 'gpmpc/prediction', STATE_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', STATE_QOS)
        self.create_subscription(PointStamped, 'gpmpc/feature', self._on_feature, LATEST_QOS)
        self.create_subscription(Vector3Stamped, 'gpmpc/heading', self._on_heading, STATE_QOS)
        self.create_subscription(Odometry, 'odom', self._on_odom, STATE_QOS)
        self._feature_stamp = -1  # [ns] of the last feature acted on: duplicates and old frames are skipped
        self.create_timer(watchdog, self._on_watchdog)
        self.create_timer(diagnostics, self._publish_diagnostics)
        self.get_logger().info(f'{kind} on the {scenario} parameters, target o* = {list(config.o_star)}, '
                               f'timeout {timeout} s')

    def _make_controller(self, config: ControllerConfig) -> Controller:
        if self._gp_file and Path(self._gp_file).is_file() and config.kind != 'tmpc':
            self.get_logger().info(f'loading the learned GP from {self._gp_file}')
            return Controller.load(self._gp_file, config)
        return Controller(config)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_heading(self, msg: Vector3Stamped) -> None:
        self._servo.on_heading(self._now(), float(msg.vector.z))

    def _on_odom(self, msg: Odometry) -> None:
        try:
            self._servo.on_odom(self._now(), *odom_velocity(msg))
        except MessageError as exc:
            self.get_logger().warning(f'odom skipped: {exc}', throttle_duration_sec=WARN_PERIOD_S)

    def _on_feature(self, msg: PointStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp <= self._feature_stamp:
            self.get_logger().warning(f'feature skipped: stamp {stamp} ns not after {self._feature_stamp} ns',
                                      throttle_duration_sec=WARN_PERIOD_S)
            return
        self._feature_stamp = stamp
        try:
            x, y = point_xy(msg)
        except MessageError as exc:
            self.get_logger().warning(f'feature rejected, stopping: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            self._publish(Command(u=np.zeros(2), status='non-finite feature'), msg.header)
            return
        command = self._servo.on_feature(self._now(), x, y)
        self._publish(command, msg.header)
        prediction = self._servo.controller.prediction
        if command.status == 'servoing' and prediction is not None:
            self._publish_prediction(prediction_bands(prediction.mean, prediction.std))

    def _on_watchdog(self) -> None:
        command = self._servo.watchdog(self._now())
        if command is not None:
            self.get_logger().warning(f'stopping the base: {command.status}', throttle_duration_sec=WARN_PERIOD_S)
            self._publish(command)

    def _publish(self, command: Command, header: Header | None = None) -> None:
        """`cmd_vel`, and `gpmpc/command` stamped with the image it answers (when it answers one)."""
        twist = Twist()
        twist.linear.x, twist.angular.z = float(command.u[0]), float(command.u[1])
        self._cmd_pub.publish(twist)
        if header is not None:
            self._stamped_pub.publish(TwistStamped(header=header, twist=twist))

    def _publish_prediction(self, bands: np.ndarray) -> None:
        msg = Float64MultiArray()
        labels = ('band', 'step', 'state')
        strides = np.cumprod(bands.shape[::-1])[::-1]
        msg.layout.dim = [MultiArrayDimension(label=label, size=int(size), stride=int(stride))
                          for label, size, stride in zip(labels, bands.shape, strides)]
        msg.data = bands.ravel().tolist()
        self._prediction_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        servo = self._servo
        counters = servo.counters
        stats = servo.controller.stats
        level = DiagnosticStatus.OK if counters.last_status in ('servoing', 'reached') else DiagnosticStatus.WARN
        values = {
            'status': counters.last_status,
            'solve_ms': f'{stats.get("solve_ms", float("nan")):.3f}',
            'step_ms': f'{stats.get("step_ms", float("nan")):.3f}',
            'solve_ms_max': f'{counters.solve_ms_max:.3f}',
            'gp_size': str(stats.get('gp_size', 0)),
            'iterations': str(stats.get('iterations', 0)),
            'cost': f'{stats.get("cost", float("nan")):.6g}',
            'steps': str(counters.steps),
            'zero_commands': str(counters.zero_commands),
            'deadline_misses': str(counters.deadline_misses),
            'state': str(None if servo.last_state is None else np.round(servo.last_state, 5).tolist()),
        }
        status = DiagnosticStatus(level=level, name='gpmpc: controller', hardware_id='gpmpc_ros',
                                  message=counters.last_status,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def destroy_node(self) -> None:
        """Send a last zero command (unless Ctrl-C already shut the context down) and save the GP if asked to."""
        if self.context.ok():
            self._publish(Command(u=np.zeros(2), status='shutdown'))
        if self._gp_file and self._servo.controller.gp is not None:
            self._servo.controller.save(self._gp_file)
            self.get_logger().info(f'saved the learned GP to {self._gp_file}')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Console script `controller_node`."""
    return run(ControllerNode, args)
