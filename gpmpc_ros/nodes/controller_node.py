"""controller_node: one GPMPC step per feature message, with a watchdog that stops the base."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from gpmpc_ros.core.controller import Controller, ControllerConfig, node_config
from gpmpc_ros.core.refit_pool import stop_background_refits
from gpmpc_ros.io.messages import NS_PER_S, MessageError, odom_velocity, point_xy, stamp_to_ns
from gpmpc_ros.io.output import output_file
from gpmpc_ros.io.parameters import check_controller, controller_table
from gpmpc_ros.nodes.common import COMMAND_QOS, LATEST_QOS, STATE_PUB_QOS, STATE_QOS, WARN_PERIOD_S, GpmpcNode, run
from gpmpc_ros.robot.servo import (FAULTS, ClockWatch, Command, LatencyWindow, Servo, diagnostic_level,
                                   diagnostic_values, prediction_bands, status_kind)

DIAGNOSTICS_NAME = 'gpmpc: controller'
#: [s wall] With use_sim_time, a /clock that has not advanced for this long since it last did or since
#: the last command stops the base. A lock-step sim holds its clock only while it renders the next
#: frame or waits for the recorder to acknowledge a command (milliseconds); a controller step, however
#: long (inline refits), is in the same callback as the command that restarts the count.
CLOCK_STALL_S = 1.0


class ControllerNode(GpmpcNode):
    """Subscribes `gpmpc/feature`, `gpmpc/heading`, `odom`; publishes `cmd_vel` and what the controller predicts.

    Also publishes `gpmpc/command` (TwistStamped: each command that answers a feature, with that
    feature's header, i.e. the image stamp; watchdog stops go to `cmd_vel` only),
    `gpmpc/prediction` (Float64MultiArray, layout band × step × state; band = mean, lower, upper of the
    95 % interval) and `diagnostics` (DiagnosticArray; WARN while steps miss the deadline or the base is
    stopped, ERROR while a fault (`servo.FAULTS`) stops it).
    """

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('controller_node', **kwargs)
        scenario, kind = (self.declare(controller_table()[name]) for name in ('scenario', 'kind'))
        # the tuning parameters' defaults are the scenario's
        values = {'scenario': scenario, 'kind': kind, 'use_sim_time': self.get_parameter('use_sim_time').value,
                  **{name: self.declare(spec) for name, spec in controller_table(scenario, kind).items()
                     if name not in ('scenario', 'kind')}}
        check_controller(values)
        timeout, deadline, fallback = values['timeout'], values['deadline'], values['deadline_fallback']
        self._latency_budget_ns = int(NS_PER_S * values['latency_budget'])
        self._wait_for_stamps, self._gp_file = values['wait_for_stamps'], values['gp_file']
        if self._gp_file:
            output_file(self._gp_file)   # a directory, or one that cannot be made, fails now, not at every save
        config = node_config(values, gp_refit=values['gp_refit'])
        # The fallback answers within the deadline even from cold: C iterations only.
        backup = (Controller(dataclasses.replace(config, kind='tmpc', cold_start_iterations=config.iterations))
                  if deadline and fallback == 'tmpc' else None)
        self._servo = Servo(self._make_controller(config), fallback=backup, timeout_s=timeout,
                            deadline_s=deadline, solve_ahead=values['solve_ahead'])
        self._servo.warm_up()
        self._latency = LatencyWindow()  # [ms] image stamp -> cmd_vel publish, on this node's clock
        self._servoing_latency = LatencyWindow()  # [ms] the same for the commands a controller step made
        self._step_times = LatencyWindow()  # [ms] controller steps (GP update + solve)
        self._step_cpu = LatencyWindow()    # [ms] their CPU time: far below step_ms = waiting for a core
        self._reported_misses = 0        # deadline misses at the last diagnostics
        self._held: PointStamped | None = None  # wait_for_stamps: the feature waiting for its inputs
        self._cmd_pub = self.create_publisher(Twist, 'cmd_vel', COMMAND_QOS)
        self._stamped_pub = self.create_publisher(TwistStamped, 'gpmpc/command', STATE_PUB_QOS)
        self._prediction_pub = self.create_publisher(Float64MultiArray, 'gpmpc/prediction', STATE_PUB_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', STATE_PUB_QOS)
        self.create_subscription(Vector3Stamped, 'gpmpc/heading', self._on_heading, STATE_QOS)
        self.create_subscription(Odometry, 'odom', self._on_odom, STATE_QOS)
        # Last: the executor serves ready subscriptions in creation order, so a frame's heading and
        # odometry that are waiting beside its feature are taken first.
        self.create_subscription(PointStamped, 'gpmpc/feature', self._on_feature, LATEST_QOS)
        # Timers on the steady clock: one on the system clock stopped for as long as the clock stepped back (a
        # 60 s NTP step: no watchdog for 60 s), one on the sim clock stops with it. The watchdog still judges
        # the inputs' ages on the node's clock, which `Servo.stale` checks for a jump back.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(values['watchdog_period'], self._on_watchdog, clock=steady)
        self._moving = False  # the last command was not zero
        self._clock_watch = ClockWatch(stall_s=CLOCK_STALL_S, ahead_s=timeout) if values['use_sim_time'] else None
        if self._clock_watch is not None:
            self.create_timer(values['watchdog_period'], self._on_clock_watchdog, clock=steady)
        self.create_timer(values['diagnostics_period'], self._publish_diagnostics, clock=steady)
        if self._gp_file and values['gp_save_period'] > 0 and self._servo.controller.gp is not None:
            self.create_timer(values['gp_save_period'], self._save_gp, clock=steady)
        self.announce(f'{kind} on the {scenario} parameters, target o* = {list(config.o_star)}, '
                      f'timeout {timeout} s, deadline {deadline} s ({fallback}), {values["gp_refit"]} GP refits')

    def _make_controller(self, config: ControllerConfig) -> Controller:
        if self._gp_file and Path(self._gp_file).is_file():
            self.announce(f'loading the learned GP from {self._gp_file}')
            return Controller.load(self._gp_file, config)
        return Controller(config)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_heading(self, msg: Vector3Stamped) -> None:
        self._servo.on_heading(self._now(), float(msg.vector.z), stamp_ns=stamp_to_ns(msg.header.stamp))
        self._input_arrived()

    def _on_odom(self, msg: Odometry) -> None:
        try:
            self._servo.on_odom(self._now(), *odom_velocity(msg), stamp_ns=stamp_to_ns(msg.header.stamp))
        except MessageError as exc:
            self.get_logger().warning(f'odom skipped: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            return
        self._input_arrived()

    def _input_arrived(self) -> None:
        if self._held is not None and not self._missing_inputs(self._held):
            held, self._held = self._held, None
            self._act(held)

    def _missing_inputs(self, msg: PointStamped) -> bool:
        """wait_for_stamps: whether the feature's heading or odometry is still on its way (`Servo.inputs_behind`)."""
        return self._wait_for_stamps and self._servo.inputs_behind(stamp_to_ns(msg.header.stamp))

    def _on_feature(self, msg: PointStamped) -> None:
        if self._missing_inputs(msg):
            self._held = msg  # a newer feature replaces a held one, as the depth-1 queue would
            return
        self._act(msg)

    def _act(self, msg: PointStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if not self._servo.new_frame(stamp):
            self.get_logger().warning(f'feature skipped: stamp {stamp} ns not after the last one',
                                      throttle_duration_sec=WARN_PERIOD_S)
            return
        try:
            x, y = point_xy(msg)
        except MessageError as exc:
            self.get_logger().warning(f'feature rejected, stopping: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            # through the Servo, so that its next step starts afresh (forgets the last transition)
            self._publish(self._servo.on_feature(self._now(), np.nan, np.nan), msg.header)
            return
        stalled = self._clock_stalled(stamp_ns=stamp)
        if stalled is not None:
            self.get_logger().warning(f'feature answered by a zero Twist: {stalled}',
                                      throttle_duration_sec=WARN_PERIOD_S)
            self._publish(self._servo.stop(stalled), msg.header)
            return
        steps = self._servo.counters.steps
        deadline = None
        if self._latency_budget_ns:
            age_ns = self.get_clock().now().nanoseconds - stamp
            deadline = time.perf_counter() + (self._latency_budget_ns - age_ns) / NS_PER_S
        command = self._servo.finished(self._servo.on_feature(self._now(), x, y, deadline=deadline), self._now())
        age_ms = self._publish(command, msg.header)
        if status_kind(command.status) in FAULTS:
            self.get_logger().warning(f'feature answered by a zero Twist: {command.status}',
                                      throttle_duration_sec=WARN_PERIOD_S)
        if self._servo.counters.steps > steps:
            self._servoing_latency.add(age_ms)
            self._step_times.add(self._servo.controller.stats['step_ms'])
            self._step_cpu.add(self._servo.controller.stats.get('step_cpu_ms', float('nan')))
        self._servo.after_command()
        prediction = self._servo.controller.prediction
        if command.status == 'servoing' and prediction is not None:
            self._publish_prediction(prediction_bands(prediction.mean, prediction.std))

    def _on_watchdog(self) -> None:
        command = self._servo.watchdog(self._now())
        if command is not None:
            self.get_logger().warning(f'stopping the base: {command.status}', throttle_duration_sec=WARN_PERIOD_S)
            self._publish(command)

    def _clock_stalled(self, *, stamp_ns: int | None = None) -> str | None:
        """With use_sim_time: why the node's clock cannot time the inputs (of the feature stamped
        `stamp_ns`): no /clock, or it stopped."""
        if self._clock_watch is None:
            return None
        return self._clock_watch.stalled(self.get_clock().now().nanoseconds, time.monotonic(), stamp_ns=stamp_ns)

    def _on_clock_watchdog(self) -> None:
        stalled = self._clock_stalled()
        if stalled is not None and self._moving:
            self.get_logger().warning(f'stopping the base: {stalled}', throttle_duration_sec=WARN_PERIOD_S)
            self._publish(self._servo.stop(stalled))

    def _publish(self, command: Command, header: Header | None = None) -> float | None:
        """`cmd_vel`, and `gpmpc/command` stamped with the image it answers (when it answers one).

        Returns the image's age at the `cmd_vel` publish [ms] (None without an image).
        """
        twist = Twist()
        twist.linear.x, twist.angular.z = float(command.u[0]), float(command.u[1])
        self._cmd_pub.publish(twist)
        self._moving = bool(np.any(command.u != 0.0))
        if self._clock_watch is not None:
            self._clock_watch.commanded(time.monotonic())
        if header is None:
            return None
        age_ms = 1e-6 * (self.get_clock().now().nanoseconds - stamp_to_ns(header.stamp))
        self._latency.add(age_ms)
        self._stamped_pub.publish(TwistStamped(header=header, twist=twist))
        return age_ms

    def _publish_prediction(self, bands: np.ndarray) -> None:
        msg = Float64MultiArray()
        labels = ('band', 'step', 'state')
        strides = np.cumprod(bands.shape[::-1])[::-1]
        msg.layout.dim = [MultiArrayDimension(label=label, size=int(size), stride=int(stride))
                          for label, size, stride in zip(labels, bands.shape, strides)]
        msg.data = bands.ravel().tolist()
        self._prediction_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        counters = self._servo.counters
        new_misses = counters.deadline_misses - self._reported_misses
        self._reported_misses = counters.deadline_misses
        level, message = diagnostic_level(self._servo, stalled=self._clock_stalled(), new_misses=new_misses)
        values = diagnostic_values(self._servo, step_ms=self._step_times, step_cpu_ms=self._step_cpu,
                                   image_to_twist_ms=self._latency, image_to_twist_servoing_ms=self._servoing_latency)
        status = DiagnosticStatus(level=bytes([level]), name=DIAGNOSTICS_NAME, hardware_id='gpmpc_ros',
                                  message=message, values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def destroy_node(self) -> None:
        """Send a last zero command (unless the context is already shut down), save the GP if asked to,
        and end the refit worker (exit would wait for its refit)."""
        if self.context.ok():
            self._publish(Command(u=np.zeros(2), status='shutdown'))
        if self._gp_file and self._servo.controller.gp is not None and self._save_gp():
            self.get_logger().info(f'saved the learned GP to {self._gp_file}')
        stop_background_refits()
        super().destroy_node()

    def _save_gp(self) -> bool:
        # On the executor thread, between steps, so the saved model is one the controller has used.
        try:
            self._servo.controller.save(self._gp_file)
        except (OSError, ValueError) as exc:   # ValueError: a model with non-finite data is not saved
            self.get_logger().error(f'cannot save the learned GP to {self._gp_file}: {exc}',
                                    throttle_duration_sec=WARN_PERIOD_S)
            return False
        return True


def main(args: list[str] | None = None) -> int:
    """Console script `controller_node`."""
    return run(ControllerNode, args)
