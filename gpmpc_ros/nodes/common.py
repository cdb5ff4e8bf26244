"""What the four nodes share: parameter descriptors, QoS profiles and the init/spin/shutdown of `main`."""
from __future__ import annotations

import gc
import sys
from collections.abc import Callable, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from gpmpc_ros.io.config import check_params_files

#: Camera images, camera_info and IMU: best effort, keep the newest (what drivers offer).
SENSOR_QOS = qos_profile_sensor_data
#: Velocity commands: reliable, depth 10, as kobuki_ros subscribes `commands/velocity`.
COMMAND_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: Derived low-rate streams (feature, heading, odometry, predictions, diagnostics).
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: Inputs where only the newest matters (the controller's feature): a late frame is dropped, not queued.
LATEST_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
#: Bad-message warnings repeat at most this often [s].
WARN_PERIOD_S = 2.0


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
    """Init rclpy, build the node, spin until Ctrl-C or shutdown, destroy it; 1 if it could not start."""
    try:
        check_params_files(sys.argv if args is None else args)
    except ValueError as exc:
        print(f'{getattr(make_node, "__name__", "node")}: cannot start: {exc}', file=sys.stderr)
        return 1
    rclpy.init(args=args)
    try:
        node = make_node()
    except (ParameterException, ValueError, OSError) as exc:
        print(f'{getattr(make_node, "__name__", "node")}: cannot start: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    # Start-up objects (modules, compiled kernels, parameters) never die: out of the collector's
    # generations, so that its full passes stay short while the node serves messages.
    gc.collect()
    gc.freeze()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemError as exc:  # Ctrl-C inside numba-compiled code surfaces as a SystemError
        if not _interrupted(exc):
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _interrupted(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among the causes of `exc`."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False
