"""What the four nodes share: parameter descriptors, QoS profiles and the init/spin/shutdown of `main`."""
from __future__ import annotations

import gc
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.logging import LoggingSeverity, get_logger_level, set_logger_level
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions

from gpmpc_ros.io.config import RosArguments, rcl_error_text
from gpmpc_ros.io.parameters import Spec, choices_text, expected

#: Camera images as published, camera_info and IMU: best effort, depth 5 (what drivers offer); perception
#: subscribes images at depth 1 (its `IMAGE_QOS`).
SENSOR_QOS = qos_profile_sensor_data
#: Velocity commands: reliable, depth 10, as kobuki_ros subscribes `commands/velocity`.
COMMAND_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: Derived low-rate streams (feature, heading, odometry, predictions, diagnostics), as subscribed.
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: The same streams as published: a reliable writer drops a sample a reader has not yet acknowledged once
#: `depth` newer ones are out, so a reader that falls behind (a recorder under load: 21 commands of a
#: 60 s lock-step run lost at depth 10) gets ~3 s at 30 Hz before it loses any.
STATE_PUB_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
#: Inputs where only the newest matters (the controller's feature): a late frame is dropped, not queued.
LATEST_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
#: Where a recorder acknowledges each message it wrote of the topic it was asked to (std_msgs/Header,
#: that message's stamp): a lock-step sim with `wait_for_recorder` steps on only once frame k is on disk.
RECORDED_TOPIC = '/recorder/recorded'
#: Bad-message warnings repeat at most this often [s].
WARN_PERIOD_S = 2.0
#: A stop signal is acted on within this [s] (the spin loop's wait).
STOP_POLL_S = 0.1
#: Set by `run` while it builds a node: the node's start-up messages wait until its command line is checked.
_hold_announcements = False


def float_param(description: str, low: float, high: float, *, read_only: bool = True) -> ParameterDescriptor:
    """Descriptor of a float parameter limited to [low, high]."""
    return ParameterDescriptor(description=description, read_only=read_only,
                               floating_point_range=[FloatingPointRange(from_value=low, to_value=high)])


def int_param(description: str, low: int, high: int, *, read_only: bool = True) -> ParameterDescriptor:
    """Descriptor of an integer parameter limited to [low, high]."""
    return ParameterDescriptor(description=description, read_only=read_only,
                               integer_range=[IntegerRange(from_value=low, to_value=high, step=1)])


def described(description: str, *, choices: Sequence[str] = (), read_only: bool = True) -> ParameterDescriptor:
    """Descriptor of a string, bool or array parameter; `choices` are listed and checked by `check_choice`."""
    if choices:
        description = f'{description} (one of: {", ".join(choices)})'
    return ParameterDescriptor(description=description, read_only=read_only,
                               additional_constraints=choices_text(choices) if choices else '')


def descriptor(spec: Spec) -> ParameterDescriptor:
    """The descriptor of a parameter of the `io.parameters` table: its range, if it is a number with one."""
    number = isinstance(spec.default, (int, float)) and not isinstance(spec.default, bool)
    if not number or spec.low is None or spec.high is None:
        return described(spec.description, choices=spec.choices, read_only=spec.read_only)
    make = int_param if isinstance(spec.default, int) else float_param
    return make(spec.description, spec.low, spec.high, read_only=spec.read_only)


def _expected(value: Any, descriptor: ParameterDescriptor | None) -> str:
    """What a parameter declared with default `value` and `descriptor` takes, for an error message."""
    bounds = descriptor and (descriptor.floating_point_range or descriptor.integer_range)
    low, high = (bounds[0].from_value, bounds[0].to_value) if bounds else (None, None)
    return expected(list(value) if isinstance(value, tuple) else value, low=low, high=high,
                    constraint=descriptor.additional_constraints if descriptor is not None else '')


class GpmpcNode(Node):
    """A Node whose declared parameters always hold a value of their default's type, and whose
    `use_sim_time` is fixed at start.

    rcl reads `[]` (in a file or after `-p name:=`) as "not set", and rclpy then hands the node None
    instead of refusing it: a TypeError deep inside the node (or at its first message)
    rather than an error naming the parameter. rclpy's own callback for `use_sim_time` switches the
    node's clock and nothing else: the clocks, timers and stale-input checks chosen for it at start
    stay as they were (on a robot without /clock, the controller's inputs were all 0 s old, its
    watchdog never fired, and it servoed on a dead gyro).
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        # rclpy declares it without a description; not read_only, so that a change is refused with the reason
        # (`use_sim_time_refusal`) rather than rclpy's bare "read-only"
        self.set_descriptor('use_sim_time', ParameterDescriptor(description=self.use_sim_time_description,
                                                                type=Parameter.Type.BOOL.value))
        self.add_on_set_parameters_callback(self._refuse_use_sim_time)   # runs before rclpy's
        self._held_announcements: list[tuple[str, str]] | None = [] if _hold_announcements else None

    def announce(self, message: str, *, level: str = 'info') -> None:
        """Log a start-up message (`level`: info or warning); under `run`, once the command line has passed
        its checks, so that a node that does not start says so in one line."""
        if self._held_announcements is None:
            self._log(level, message)
        else:
            self._held_announcements.append((level, message))

    def release_announcements(self) -> None:
        """Log the start-up messages held so far; later ones go out at once."""
        held, self._held_announcements = self._held_announcements or [], None
        for level, message in held:
            self._log(level, message)

    def _log(self, level: str, message: str) -> None:
        # one call site per severity: rclpy refuses a second severity from the same line
        if level == 'warning':
            self.get_logger().warning(message)
        else:
            self.get_logger().info(message)

    #: rclpy's `use_sim_time`, as this node takes it.
    use_sim_time_description = ('[bool] time from the /clock topic (a lock-step sim) instead of the system clock; '
                                'fixed at start: a change at run time is refused (restart the node)')

    def use_sim_time_refusal(self, value: Any) -> str:
        """Why `use_sim_time` cannot become `value` at run time, and what to do instead."""
        return (f'parameter use_sim_time cannot be set at run time: restart {self.get_name()} with '
                f'-p use_sim_time:={str(value).lower()}')

    def _refuse_use_sim_time(self, params: list[Parameter]) -> SetParametersResult:
        for param in params:
            if param.name == 'use_sim_time':
                return SetParametersResult(successful=False, reason=self.use_sim_time_refusal(param.value))
        return SetParametersResult(successful=True)

    def declare_parameter(self, name: str, value: Any = None, descriptor: ParameterDescriptor | None = None,
                          ignore_override: bool = False) -> Parameter:
        """As Node's; a ValueError naming the parameter and what it takes if it was set to no value."""
        parameter = super().declare_parameter(name, value, descriptor, ignore_override)
        if parameter.type_ == Parameter.Type.NOT_SET and value is not None:
            raise ValueError(f'parameter {name}: set to [] (no value), expected {_expected(value, descriptor)}')
        return parameter

    def declare(self, spec: Spec) -> Any:
        """Declare the parameter of `spec` (`descriptor`); its value, checked against its choices if it has any."""
        value = self.declare_parameter(spec.name, spec.default, descriptor(spec)).value
        return check_choice(spec.name, value, spec.choices) if spec.choices else value


def check_choice(name: str, value: str, choices: Sequence[str]) -> str:
    """`value` if it is one of `choices`, else a ValueError naming the parameter and the choices."""
    if value not in choices:
        raise ValueError(f'parameter {name}={value!r} not allowed, expected one of {list(choices)}')
    return value


def _init(args: list[str] | None) -> None:
    """rclpy.init without signal handlers; a command line rcl cannot parse is a ValueError (`rcl_error_text`).

    rcl also logs "Failed to parse global arguments" itself: its logger is silenced for the init,
    so that the error is the one line the node prints.
    """
    set_logger_level('rcl', LoggingSeverity.FATAL)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLError as exc:
        raise ValueError(rcl_error_text(str(exc))) from None
    finally:
        if get_logger_level('rcl') == LoggingSeverity.FATAL:   # not set by the command line's --log-level
            set_logger_level('rcl', LoggingSeverity.UNSET)


def run(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init rclpy, build the node, spin until SIGINT/SIGTERM or shutdown, destroy it; 1 if it could not start.

    The signals only ask the spin loop to stop: rclpy's own handlers raise KeyboardInterrupt
    wherever the main thread is, which could abort a controller step half-way through a GP update,
    and destroy_node then saved that half-updated model (a restart died on it). Here the callback
    that is running completes, then the node shuts down (within `STOP_POLL_S`).
    """
    argv = sys.argv if args is None else args
    try:
        ros_arguments = RosArguments(argv)
        _init(args)
    except ValueError as exc:
        print(f'{getattr(make_node, "__name__", "node")}: cannot start: {exc}', file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    global _hold_announcements
    try:
        _hold_announcements = True
        try:
            node = make_node()
        finally:
            _hold_announcements = False
        name = node.get_fully_qualified_name()
        unknown = ros_arguments.unknown_parameters(name, node.has_parameter)
        # a misspelt or unsupported key, or a -p that a file's value prevails over (even an invalid one),
        # would otherwise be ignored without a word
        errors = [f'unknown parameter(s) {", ".join(unknown)}; {node.get_name()} declares: '
                  f'{", ".join(sorted(node.get_parameters_by_prefix("")))}'] if unknown else []
        errors += ros_arguments.shadowed_overrides(name)
        errors += ros_arguments.ignored_overrides(
            name, lambda parameter: node.get_parameter(parameter).value if node.has_parameter(parameter) else None)
        if errors:
            node.destroy_node()
            raise ValueError('; '.join(errors))
        node.release_announcements()
        for sentence in ros_arguments.files_without_section(name):
            node.get_logger().warning(sentence)
    except (ParameterException, ValueError, OSError) as exc:
        print(f'{getattr(make_node, "__name__", "node")}: cannot start: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    # Start-up objects (modules, compiled kernels, parameters) never die: out of the collector's
    # generations, so that its full passes stay short while the node serves messages.
    gc.collect()
    gc.freeze()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set() and executor.context.ok():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except ExternalShutdownException:
        pass
    finally:
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
