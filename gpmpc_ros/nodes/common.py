"""What the four nodes share: parameter descriptors, QoS profiles and the init/spin/shutdown of `main`."""
from __future__ import annotations

import gc
import signal
import sys
import threading
from collections.abc import Callable, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions

from gpmpc_ros.io.config import check_params_files, unknown_parameters

#: Camera images, camera_info and IMU: best effort, keep the newest (what drivers offer).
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


def float_param(description: str, low: float, high: float, *, read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a float parameter limited to [low, high]."""
    return ParameterDescriptor(description=description, read_only=read_only,
                               floating_point_range=[FloatingPointRange(from_value=low, to_value=high)])


def int_param(description: str, low: int, high: int, *, read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of an integer parameter limited to [low, high]."""
    return ParameterDescriptor(description=description, read_only=read_only,
                               integer_range=[IntegerRange(from_value=low, to_value=high, step=1)])


def described(description: str, *, choices: Sequence[str] = (), read_only: bool = True) -> ParameterDescriptor:
    """Descriptor of a string, bool or array parameter; `choices` are listed and checked by `check_choice`."""
    if choices:
        description = f'{description} (one of: {", ".join(choices)})'
    return ParameterDescriptor(description=description, read_only=read_only,
                               additional_constraints=f'one of {list(choices)}' if choices else '')


def check_choice(name: str, value: str, choices: Sequence[str]) -> str:
    """`value` if it is one of `choices`, else a ValueError naming the parameter and the choices."""
    if value not in choices:
        raise ValueError(f'parameter {name}={value!r} not allowed, expected one of {list(choices)}')
    return value


def run(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init rclpy, build the node, spin until SIGINT/SIGTERM or shutdown, destroy it; 1 if it could not start.

    The signals only ask the spin loop to stop: rclpy's own handlers raise KeyboardInterrupt
    wherever the main thread is, which could abort a controller step half-way through a GP update,
    and destroy_node then saved that half-updated model (a restart died on it). Here the callback
    that is running completes, then the node shuts down (within `STOP_POLL_S`).
    """
    argv = sys.argv if args is None else args
    try:
        check_params_files(argv)
    except ValueError as exc:
        print(f'{getattr(make_node, "__name__", "node")}: cannot start: {exc}', file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = make_node()
        unknown = unknown_parameters(argv, node.get_name(), node.has_parameter)
        if unknown:  # a misspelt or unsupported key would otherwise be ignored without a word
            message = (f'unknown parameter(s) {", ".join(unknown)}; {node.get_name()} declares: '
                       f'{", ".join(sorted(node.get_parameters_by_prefix("")))}')
            node.destroy_node()
            raise ValueError(message)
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
