"""Shared test fixtures: every test run gets its own DDS domain, localhost-only discovery, and writes its
rcl logs and Hypothesis' files into a temporary directory."""
import atexit
import os
import shutil
import tempfile

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


def run_domain(pid: int, shell_domain: str | None) -> int:
    """The run's ROS_DOMAIN_ID, 100..199 from the pid, never the shell's (a robot's: the tests publish cmd_vel)."""
    domain = 100 + pid % 100
    return 100 + (pid + 1) % 100 if str(domain) == shell_domain else domain


# Forced, not defaulted: a shell that exports a robot's domain or SUBNET discovery must not carry the tests'
# full-speed commands to the robot (a listener on the shell's domain received 119 of them).
os.environ['ROS_DOMAIN_ID'] = str(run_domain(os.getpid(), os.environ.get('ROS_DOMAIN_ID')))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_STATIC_PEERS', None)  # rmw contacts static peers whatever the range
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')
# Every node process, and this one, writes an rcl log file (~/.ros/log by default); Hypothesis writes
# .hypothesis/ into the working directory even with database=None.
_SCRATCH = tempfile.mkdtemp(prefix='gpmpc_test_')
atexit.register(shutil.rmtree, _SCRATCH, ignore_errors=True)
os.environ['ROS_LOG_DIR'] = os.path.join(_SCRATCH, 'ros_log')
os.environ['HYPOTHESIS_STORAGE_DIRECTORY'] = os.path.join(_SCRATCH, 'hypothesis')


def _process_running(pid: int) -> bool:
    """Running: neither gone nor a zombie left for a parent that does not reap."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


def _table1_controller(steps: int):
    """A Table 1 GPMPC controller run `steps` closed-loop steps (its GP holding data), and the state it is at."""
    from gpmpc_ros.analysis.paper_study import O0_TABLE1
    from gpmpc_ros.core.controller import Controller, ControllerConfig
    from gpmpc_ros.core.plant import Plant, PlantConfig

    ctrl = Controller(ControllerConfig.table1('gpmpc'))
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(steps):
        o = plant.step(ctrl.step(o))
    return ctrl, o


@pytest.fixture
def table1_controller():
    """steps -> (a fresh Table 1 GPMPC controller that many steps in, the state it is at)."""
    return _table1_controller


@pytest.fixture(scope='module')
def learned():
    """A GPMPC controller 15 steps into Table 1, its GP holding data, and the state it is at (one per module)."""
    return _table1_controller(15)


@pytest.fixture
def process_running():
    """pid -> whether that process still runs (for tests that kill a process and check what it left)."""
    return _process_running


@pytest.fixture
def ros():
    """A fresh context, executor and probe node; yields (context, executor, probe)."""
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    probe = Node('probe', context=context)
    executor.add_node(probe)
    yield context, executor, probe
    executor.shutdown()
    for node in executor.get_nodes():
        node.destroy_node()
    rclpy.try_shutdown(context=context)
