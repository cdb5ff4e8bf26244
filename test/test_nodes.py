"""The nodes in-process with rclpy: known input → expected output; bad input → skipped, node alive."""
import dataclasses
import json
import math
import re
import signal
import subprocess
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist, TwistStamped, Vector3, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, Imu
from std_msgs.msg import Header

from gpmpc_ros.commands.loop import node_executable
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.nodes.common import COMMAND_QOS, SENSOR_QOS, STATE_QOS
from gpmpc_ros.nodes.controller_node import ControllerNode
from gpmpc_ros.nodes.gyro_node import GyroNode
from gpmpc_ros.nodes.perception_node import PerceptionNode
from gpmpc_ros.nodes.sim_robot_node import SimRobotNode
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.render import PAPER_INTRINSICS
from gpmpc_ros.robot.servo import Servo
from gpmpc_ros.robot.sim import SimRobot, check_tag_views
from rclpy_helpers import spin_until

INTRINSICS = tuple(PAPER_INTRINSICS.values())


def collect(probe, msg_type, topic, qos=STATE_QOS):
    received = []
    probe.create_subscription(msg_type, topic, received.append, qos)
    return received


def connected(executor, publisher):
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0), 'no subscriber matched'


def controller_inputs(executor, probe):
    """Publishers of the controller's feature, heading and odometry, each matched with a subscriber."""
    pubs = tuple(probe.create_publisher(msg_type, topic, STATE_QOS) for msg_type, topic in
                 ((PointStamped, 'gpmpc/feature'), (Vector3Stamped, 'gpmpc/heading'), (Odometry, 'odom')))
    for pub in pubs:
        connected(executor, pub)
    return pubs


def stamp(t):
    sec = int(t)
    return {'sec': sec, 'nanosec': int(round((t - sec) * 1e9))}


def send_frame(executor, inputs, t, *, x=0.5, y=0.07, settle_s=0.05, input_t=None):
    """Heading and odometry stamped `input_t` (None: unstamped), then, `settle_s` [s] of spinning later,
    the feature (x, y) stamped t, on `controller_inputs`' publishers; returns the feature message."""
    feature_pub, heading_pub, odom_pub = inputs
    heading, odometry = Vector3Stamped(), Odometry()
    heading.vector.z = -math.pi / 6
    if input_t is not None:
        for msg in (heading, odometry):
            msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(input_t).values()
    heading_pub.publish(heading)
    odom_pub.publish(odometry)
    spin_until(executor, lambda: False, settle_s)   # so that they are in before the feature
    feature = PointStamped()
    feature.header.stamp.sec, feature.header.stamp.nanosec = stamp(t).values()
    feature.point.x, feature.point.y = x, y
    feature_pub.publish(feature)
    return feature


def imu(t, rate, *, rate_covariance=0.0):
    msg = Imu()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
    msg.angular_velocity.z = rate
    msg.angular_velocity_covariance[0] = rate_covariance
    return msg


def test_gyro_integrates_and_skips_bad_samples(ros):
    context, executor, probe = ros
    executor.add_node(GyroNode(context=context, parameter_overrides=[
        Parameter('initial_heading', value=-math.pi / 6), Parameter('bias_duration', value=0.0)]))
    headings = collect(probe, Vector3Stamped, 'gpmpc/heading')
    pub = probe.create_publisher(Imu, 'imu', SENSOR_QOS)
    connected(executor, pub)
    samples = [imu(1.0, 0.0), imu(1.1, 0.5), imu(1.05, 9.0),        # out of order: skipped
               imu(1.2, math.nan), imu(1.3, 0.5),                    # NaN: skipped, then 0.2 s at 0.5
               imu(1.35, 9.0, rate_covariance=-1.0)]                 # "no angular velocity": skipped
    for msg in samples:
        pub.publish(msg)
        spin_until(executor, lambda: False, 0.05)
    assert spin_until(executor, lambda: len(headings) >= 3)
    assert [h.vector.z for h in headings] == pytest.approx([-math.pi / 6, -math.pi / 6 + 0.05, -math.pi / 6 + 0.15])
    assert headings[-1].header.stamp.sec == 1 and headings[-1].header.stamp.nanosec == 300_000_000


@pytest.mark.parametrize('report', [False, True])
def test_gyro_reports_its_calibration_only_when_asked(ros, report):
    context, executor, probe = ros
    executor.add_node(GyroNode(context=context, parameter_overrides=[
        Parameter('bias_duration', value=0.1), Parameter('report_calibration', value=report)]))
    headings = collect(probe, Vector3Stamped, 'gpmpc/heading')
    pub = probe.create_publisher(Imu, 'imu', SENSOR_QOS)
    connected(executor, pub)
    for k in range(4):  # still period 1.0-1.1 s (its last sample ends it), then 0.05 s at bias + 0.2
        pub.publish(imu(1.0 + 0.05 * k, 0.01 + 0.2 * (k == 3)))
        spin_until(executor, lambda: False, 0.05)
    assert spin_until(executor, lambda: len(headings) >= (4 if report else 1))
    z = [h.vector.z for h in headings]
    assert all(math.isnan(v) for v in z[:-1]) and len(z) == (4 if report else 1)
    assert z[-1] == pytest.approx(0.2 * 0.05)


def _image(o, *, encoding='rgb8', t=1.0):
    sim = SimRobot(PlantConfig.ideal(), np.array(o, float), tag_size=0.16, tag_id=0, intrinsics=INTRINSICS)
    fields = array_to_image(sim.image())
    msg = Image(**fields)
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
    info = CameraInfo(**sim.camera_info())
    return msg, info


def _broken(kind):
    msg, _ = _image([0.1, 0.15, 0.0, 0.0, 0.0])
    if kind == 'encoding':
        msg.encoding = 'yuv422'
    elif kind == 'truncated':
        msg.data = msg.data[: len(msg.data) // 2]
    elif kind == 'step':
        msg.step = msg.width  # too short for rgb8
    elif kind == 'zero stamp':  # a good image: passed on before, acted on once, then "feature older than ..."
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
    return msg


@pytest.mark.parametrize('bad', ['encoding', 'truncated', 'step', 'zero stamp'])
def test_perception_rendered_pose_to_feature_and_bad_images_skipped(ros, bad):
    context, executor, probe = ros
    executor.add_node(PerceptionNode(context=context))
    features = collect(probe, PointStamped, 'gpmpc/feature')
    image_pub = probe.create_publisher(Image, 'camera/color/image_raw', SENSOR_QOS)
    info_pub = probe.create_publisher(CameraInfo, 'camera/color/camera_info', SENSOR_QOS)
    connected(executor, image_pub)
    good, info = _image([0.1, 0.15, 0.0, 0.0, 0.0], t=2.5)
    for _ in range(3):
        info_pub.publish(info)
        spin_until(executor, lambda: False, 0.05)
        image_pub.publish(_broken(bad))
        spin_until(executor, lambda: False, 0.05)
    assert features == []
    image_pub.publish(good)
    assert spin_until(executor, lambda: len(features) == 1)
    assert (features[0].point.x, features[0].point.y) == pytest.approx((0.1, 0.15), abs=1e-3)
    assert (features[0].header.stamp.sec, features[0].header.stamp.nanosec) == (2, 500_000_000)


def test_the_controllers_timers_run_on_the_steady_clock(ros):
    """On the system clock, the watchdog stopped for as long as the clock stepped back (tester N: after a
    60 s step, 2 commands in 3 s and no stop)."""
    from rclpy.clock import ClockType

    context, _, _ = ros
    node = ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('gp_file', value='')])
    try:
        assert node.timers and all(timer.clock.clock_type == ClockType.STEADY_TIME for timer in node.timers)
    finally:
        node.destroy_node()


def test_controller_stops_on_stale_input_and_nan(ros):
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('timeout', value=0.25)]))
    commands = collect(probe, Twist, 'cmd_vel', COMMAND_QOS)
    inputs = controller_inputs(executor, probe)
    for k in range(5):
        send_frame(executor, inputs, 1.0 + k / 30, settle_s=0.0)
        assert spin_until(executor, lambda: len(commands) > k)
    assert any(abs(c.linear.x) + abs(c.angular.z) > 0 for c in commands), 'never servoed'
    # No more input: the watchdog stops the base (its latency is a `gpmpc stress` figure, not asserted here).
    assert spin_until(executor, lambda: commands[-1].linear.x == 0.0 and commands[-1].angular.z == 0.0, 5.0)
    n = len(commands)
    send_frame(executor, inputs, 1.0 + 10 / 30, x=math.nan, settle_s=0.0)
    assert spin_until(executor, lambda: len(commands) > n)
    assert (commands[-1].linear.x, commands[-1].angular.z) == (0.0, 0.0)


def test_controller_on_sim_time_stops_without_clock_and_when_the_clock_stops(ros):
    """Input ages are measured on the sim clock: before, with no /clock or a stopped one, no input ever
    grew old and the watchdog (a timer on that clock) never fired, so the last command stayed; nor did
    the diagnostics, on that clock too."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('use_sim_time', value=True),
        Parameter('diagnostics_period', value=0.1)]))
    commands = collect(probe, Twist, 'cmd_vel', COMMAND_QOS)
    diagnostics = collect(probe, DiagnosticArray, 'diagnostics')
    clock_pub = probe.create_publisher(Clock, '/clock', 10)
    inputs = controller_inputs(executor, probe)
    send_frame(executor, inputs, 1.0, settle_s=0.05)
    assert spin_until(executor, lambda: len(commands) == 1)
    assert (commands[0].linear.x, commands[0].angular.z) == (0.0, 0.0)   # no /clock yet
    for k in range(1, 8):
        clock_pub.publish(Clock(clock=Time(**stamp(1.0 + k / 30))))
        send_frame(executor, inputs, 1.0 + k / 30)
        assert spin_until(executor, lambda: len(commands) > k)
    assert abs(commands[-1].linear.x) + abs(commands[-1].angular.z) > 0, 'never servoed'
    # The clock and every input stop: a zero within the stall limit of wall time
    assert spin_until(executor, lambda: commands[-1].linear.x == 0.0 and commands[-1].angular.z == 0.0, 5.0)
    # ... and the diagnostics keep coming, saying why (the stall counts again from that zero command)
    assert spin_until(executor, lambda: diagnostics[-1].status[0].level == DiagnosticStatus.ERROR, 3.0)
    assert '/clock stopped' in diagnostics[-1].status[0].message


def _servo_inputs(servo, now):
    servo.on_heading(now, -math.pi / 6)
    servo.on_odom(now, 0.0, 0.0)


@pytest.mark.parametrize('heading_first', [True, False])
def test_servo_uses_a_stream_from_the_frame_after_its_first_message(heading_first):
    """The gyro's first heading and its frame's feature race between processes: either order, one command."""
    servo = Servo(Controller(ControllerConfig.experiment('gpmpc', horizon=10)))
    frames = [(k, 10**9 + k * 33_333_333) for k in range(3)]
    statuses = []
    for k, stamp in frames:
        now = stamp * 1e-9
        servo.on_odom(now, 0.0, 0.0, stamp_ns=stamp)
        assert servo.new_frame(stamp)
        if k and heading_first:  # the heading stream starts at frame 1
            servo.on_heading(now, -math.pi / 6, stamp_ns=stamp)
        statuses.append(servo.on_feature(now, 0.5, 0.07).status)
        if k and not heading_first:
            servo.on_heading(now, -math.pi / 6, stamp_ns=stamp)
    assert statuses == ['no heading yet', 'no heading yet', 'servoing']


def test_servo_deadline_falls_back_to_tmpc_and_counts():
    """A deadline no step can meet: after the first (cold, exempt) step every command is the T-MPC's,
    as if T-MPC had taken over alone; the controller's own solves then stay C iterations long."""
    config = ControllerConfig.experiment('gpmpc', horizon=10)
    tmpc = dataclasses.replace(config, kind='tmpc')
    late = Servo(Controller(config), fallback=Controller(tmpc), deadline_s=1e-9)
    alone = Servo(Controller(tmpc))
    _servo_inputs(late, 1.0)
    first = late.on_feature(1.0, 0.5, 0.07)
    assert first.status == 'servoing' and late.controller.stats['cold']
    for k in range(1, 5):
        now = 1.0 + k / 30
        for servo in (late, alone):
            _servo_inputs(servo, now)
        fallback, reference = late.on_feature(now, 0.5, 0.07), alone.on_feature(now, 0.5, 0.07)
        assert fallback.status.startswith('deadline fallback') and reference.status == 'servoing'
        np.testing.assert_allclose(fallback.u, reference.u, atol=1e-12)
        assert np.any(fallback.u)
        assert not late.controller.stats['cold']
        assert late.controller.stats['iterations'] <= config.iterations
    c = late.counters
    assert (c.steps, c.deadline_misses, c.deadline_fallbacks, c.zero_commands) == (5, 4, 4, 0)


def test_servo_deadline_without_fallback_gives_zero():
    servo = Servo(Controller(ControllerConfig.experiment('tmpc', horizon=10)), deadline_s=1e-9)
    _servo_inputs(servo, 1.0)
    assert servo.on_feature(1.0, 0.5, 0.07).status == 'servoing'   # the cold first solve: no deadline
    _servo_inputs(servo, 1.0 + 1 / 30)
    command = servo.on_feature(1.0 + 1 / 30, 0.5, 0.07)
    assert command.status.startswith('deadline missed')
    assert not np.any(command.u)
    assert (servo.counters.deadline_misses, servo.counters.deadline_fallbacks) == (1, 0)


def test_controller_node_reports_deadline_fallbacks_and_skips_repeated_frames(ros):
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('deadline', value=1e-9), Parameter('horizon', value=10),
        Parameter('diagnostics_period', value=0.1)]))
    commands = collect(probe, TwistStamped, 'gpmpc/command')
    diagnostics = collect(probe, DiagnosticArray, 'diagnostics')
    inputs = controller_inputs(executor, probe)
    feature_pub = inputs[0]
    for k in (0, 1, 1, 2):  # frame 1 twice, as a lock-step resend delivers it
        feature = send_frame(executor, inputs, 1.0 + k / 30)
        spin_until(executor, lambda: False, 0.1)
    assert spin_until(executor, lambda: len(commands) >= 3)
    spin_until(executor, lambda: False, 0.3)
    assert len(commands) == 3

    def values():
        status = diagnostics[-1].status[0]
        return status, {kv.key: kv.value for kv in status.values}

    # Cold solves (no warm start) have no deadline: the first one, and frame 2's, after the watchdog
    # stopped the base in the 0.3 s without a new frame; only frame 1 (warm) falls back.
    assert spin_until(executor, lambda: diagnostics and values()[1]['deadline_fallbacks'] == '1')
    status, v = values()
    assert v['deadline_misses'] == '1' and v['steps'] == '3'
    assert status.level == DiagnosticStatus.WARN
    assert v['image_to_twist_ms_n'] == '3'
    assert v['image_to_twist_servoing_ms_n'] == '3'  # each made by a step (the third by its fallback)
    feature.header.stamp.sec, feature.header.stamp.nanosec = stamp(1.0 + 3 / 30).values()
    feature.point.x = math.nan  # answered by a zero command, with no step
    feature_pub.publish(feature)
    assert spin_until(executor, lambda: values()[1]['image_to_twist_ms_n'] == '4')
    assert values()[1]['image_to_twist_servoing_ms_n'] == '3'


def test_controller_latency_budget_counts_from_the_image_stamp(ros):
    """Features stamped 1 s after the epoch are ~56 years old on the node's wall clock: past any
    budget, so each warm solve runs one iteration (the cold first one is exempt). The timeout is long:
    on a loaded machine a heading older than the default 0.25 s stopped the base, and the next solve
    was cold again (50 iterations)."""
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('horizon', value=10), Parameter('latency_budget', value=0.02), Parameter('timeout', value=5.0),
        Parameter('diagnostics_period', value=0.05)]))
    diagnostics = collect(probe, DiagnosticArray, 'diagnostics')
    inputs = controller_inputs(executor, probe)
    iterations = []

    def values():
        return {kv.key: kv.value for kv in diagnostics[-1].status[0].values} if diagnostics else {}

    for k in range(3):
        send_frame(executor, inputs, 1.0 + k / 30)
        # the diagnostics of this frame's step (on a loaded machine the frame can arrive after several)
        assert spin_until(executor, lambda: int(values().get('steps', 0)) > k)
        iterations.append(int(values()['iterations']))
    assert iterations[0] > 1 and iterations[1:] == [1, 1], iterations


def test_controller_refuses_a_latency_budget_on_sim_time(ros):
    context, _, _ = ros
    with pytest.raises(ValueError, match='latency_budget must be 0 with use_sim_time'):
        ControllerNode(context=context, parameter_overrides=[Parameter('latency_budget', value=0.02),
                                                             Parameter('use_sim_time', value=True)])


def test_controller_waits_for_the_heading_and_odometry_of_the_feature_stamp(ros):
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('horizon', value=10), Parameter('wait_for_stamps', value=True)]))
    commands = collect(probe, TwistStamped, 'gpmpc/command')
    feature_pub, heading_pub, odom_pub = controller_inputs(executor, probe)

    def inputs(t):
        heading, odom = Vector3Stamped(), Odometry()
        heading.vector.z = -math.pi / 6
        for msg, pub in ((heading, heading_pub), (odom, odom_pub)):
            msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
            pub.publish(msg)
        spin_until(executor, lambda: False, 0.05)

    def feature(t):
        msg = PointStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
        msg.point.x, msg.point.y = 0.5, 0.07
        feature_pub.publish(msg)
        spin_until(executor, lambda: False, 0.1)

    inputs(1.0)
    feature(1.0)
    assert spin_until(executor, lambda: len(commands) == 1)
    feature(1.1)  # before its heading and odometry: held
    assert len(commands) == 1
    inputs(1.1)
    assert spin_until(executor, lambda: len(commands) == 2)
    assert (commands[1].header.stamp.sec, commands[1].header.stamp.nanosec) == (1, 100_000_000)


def test_controller_saves_the_learned_gp_periodically(ros, tmp_path):
    context, executor, probe = ros
    gp_file = tmp_path / 'gp.npz'
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('horizon', value=5), Parameter('gp_file', value=str(gp_file)),
        Parameter('gp_save_period', value=0.2)]))
    # saved without a shutdown: what a SIGKILL leaves behind is the last period's model
    assert spin_until(executor, gp_file.is_file, 5.0)
    assert Controller.load(gp_file, ControllerConfig.experiment()).gp is not None


def test_controller_refuses_a_gp_file_for_tmpc(ros, tmp_path):
    """Before, the file was ignored without a word: T-MPC has no GP."""
    context, _, _ = ros
    with pytest.raises(ValueError, match="parameter gp_file: kind 'tmpc' .* has no GP to load or save"):
        ControllerNode(context=context, parameter_overrides=[Parameter('kind', value='tmpc'),
                                                             Parameter('gp_file', value=str(tmp_path / 'gp.npz'))])


def test_controller_refuses_a_damaged_gp_file(ros, tmp_path):
    context, _, _ = ros
    gp_file = tmp_path / 'gp.npz'
    gp_file.write_bytes(b'PK\x03\x04 cut short')
    with pytest.raises(ValueError, match='gp.npz: not a GP model'):
        ControllerNode(context=context, parameter_overrides=[Parameter('gp_file', value=str(gp_file))])


@pytest.mark.parametrize('scenario', ['experiment', 'table1'])
def test_controller_tuning_parameters_default_to_the_scenario_and_override_it(ros, scenario):
    context, _, _ = ros
    make = ControllerConfig.experiment if scenario == 'experiment' else ControllerConfig.table1
    preset = make(gp_refit='background')  # the node's default
    default = ControllerNode(context=context, parameter_overrides=[Parameter('scenario', value=scenario)])
    assert default._servo.controller.config == preset
    assert list(default.get_parameter('R').value) == list(preset.R)
    tuned = ControllerNode(context=context, parameter_overrides=[
        Parameter('scenario', value=scenario), Parameter('Q', value=[1.0, 2.0, 0.3, 0.0, 0.0]),
        Parameter('o_star', value=[0.0, 0.1, 0.0, 0.0, 0.0]), Parameter('gp_budget', value=50)])
    config = tuned._servo.controller.config
    assert (config.Q, config.o_star, config.gp_budget) == ((1.0, 2.0, 0.3, 0.0, 0.0), (0.0, 0.1, 0.0, 0.0, 0.0), 50)
    assert config == dataclasses.replace(preset, Q=config.Q, o_star=config.o_star, gp_budget=50)
    for node in (default, tuned):
        node.destroy_node()


@pytest.mark.parametrize('o0, visible', [((0.5, 0.07), True), ((0.0, 0.1), True), ((0.56, 0.07), False),
                                         ((-0.6, 0.1), False), ((0.0, 0.4), False)])
def test_sim_knows_whether_its_tag_is_in_view(o0, visible):
    sim = SimRobot(PlantConfig.experiment(), np.array([*o0, -math.pi / 6, 0.0, 0.0]), tag_size=0.16, tag_id=0,
                   intrinsics=INTRINSICS)
    assert sim.tag_in_view() is visible


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_a_node_cleanly_after_its_callback(tmp_path, sig):
    """The controller, mid-servo, saves a consistent GP and exits 0 on SIGINT or SIGTERM."""
    from gpmpc_ros.commands.loop import node_executable

    gp_file = tmp_path / 'gp.npz'
    node = subprocess.Popen([node_executable('controller_node'), '--ros-args', '-p', f'gp_file:={gp_file}',
                             '-p', 'horizon:=5'], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = Node('probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    try:
        pubs = [probe.create_publisher(t, name, STATE_QOS) for t, name in
                ((Vector3Stamped, 'gpmpc/heading'), (Odometry, 'odom'), (PointStamped, 'gpmpc/feature'))]
        commands = collect(probe, Twist, 'cmd_vel', COMMAND_QOS)
        # up once its watchdog's zero commands arrive (other subscribers may share the domain)
        assert spin_until(executor, lambda: len(commands) > 0, 60.0), 'node not up'
        for k in range(60):  # steps in flight when the signal comes
            t = time.time()
            for pub, msg in zip(pubs, (Vector3Stamped(), Odometry(), PointStamped())):
                msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
                if isinstance(msg, PointStamped):
                    msg.point.x, msg.point.y = 0.5 - 0.001 * k, 0.07
                pub.publish(msg)
            spin_until(executor, lambda: False, 0.02)
        assert any(c.linear.x or c.angular.z for c in commands), 'never servoed'
        node.send_signal(sig)
        output, _ = node.communicate(timeout=10.0)
    finally:
        node.kill()
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
    assert node.returncode == 0, output
    assert 'Traceback' not in output, output
    assert Controller.load(gp_file, ControllerConfig.experiment()).gp.n_points > 0, output


def test_servo_solving_ahead_prepares_only_after_its_own_commands():
    servo = Servo(Controller(ControllerConfig.experiment('gpmpc', horizon=10)), solve_ahead=True)
    _servo_inputs(servo, 1.0)
    assert servo.on_feature(1.0, 0.5, 0.07).status == 'servoing'
    servo.after_command()
    assert servo.controller.prepared is not None
    o = servo.controller.prepared.o
    servo.on_heading(1.0 + 1 / 30, o[2])
    servo.on_odom(1.0 + 1 / 30, o[3], o[4])
    assert servo.on_feature(1.0 + 1 / 30, o[0], o[1]).status == 'servoing'
    assert servo.counters.ahead == 1 and servo.controller.stats['step_ms'] < 5.0
    servo.after_command()
    assert servo.watchdog(2.0).status.endswith('older than 0.250 s')   # stale: zero, and no preparation
    servo.after_command()
    assert servo.controller.prepared is not None   # the earlier one; the next step resets the controller
    _servo_inputs(servo, 2.0)
    assert servo.on_feature(2.0, 0.5, 0.07).status == 'servoing'
    assert servo.counters.ahead == 1 and servo.controller.stats['cold']


def test_controller_node_solving_ahead_answers_a_predicted_state_by_feedback(ros):
    context, executor, probe = ros
    node = ControllerNode(context=context, parameter_overrides=[
        Parameter('solve_ahead', value=True), Parameter('horizon', value=10), Parameter('diagnostics_period', value=0.1)])
    executor.add_node(node)
    commands = collect(probe, TwistStamped, 'gpmpc/command')
    diagnostics = collect(probe, DiagnosticArray, 'diagnostics')
    feature_pub, heading_pub, odom_pub = controller_inputs(executor, probe)
    o = np.array([0.5, 0.07, -math.pi / 6, 0.0, 0.0])
    for k in range(2):
        heading, odom, feature = Vector3Stamped(), Odometry(), PointStamped()
        heading.vector.z = float(o[2])
        odom.twist.twist.linear.x, odom.twist.twist.angular.z = float(o[3]), float(o[4])
        feature.header.stamp.sec, feature.header.stamp.nanosec = stamp(1.0 + k / 30).values()
        feature.point.x, feature.point.y = float(o[0]), float(o[1])
        heading_pub.publish(heading)
        odom_pub.publish(odom)
        spin_until(executor, lambda: False, 0.05)
        feature_pub.publish(feature)
        assert spin_until(executor, lambda: len(commands) > k)
        o = node._servo.controller.prepared.o     # the next frame exactly where the model predicts it
    values = lambda: {kv.key: kv.value for kv in diagnostics[-1].status[0].values}
    assert spin_until(executor, lambda: diagnostics and values()['steps'] == '2')
    assert values()['ahead'] == '1' and float(values()['prepare_ms']) > 0.0
    # the visibility filter's last action on the command, and its margin (x_i, y_i)
    assert values()['visibility'] in ('inside', 'moved', 'one-step', 'mean-inside', 'outside')
    assert len(json.loads(values()['visibility_margin'])) == 2


# --- start-up errors ------------------------------------------------------------------------------------

@pytest.mark.parametrize('node, params, args, named', [
    # what rcl cannot parse: before, its 16-line traceback
    ('controller_node', 'controller_node:\n  ros__parameters:\n    Q: [1, 3, 0.5, 0, 0]\n', [],
     ['params.yaml line 3 (Q: [1, 3, 0.5, 0, 0]): a list mixes types', 'write Q: [1.0, 3.0, 0.5, 0.0, 0.0]']),
    ('gyro_node', None, ['-p', 'Q:=[1,3,0.5,0,0]'], ['-p Q:=[1,3,0.5,0,0]: a list mixes types',
                                                     'write Q:=[1.0, 3.0, 0.5, 0.0, 0.0]']),
    ('gyro_node', 'perception_node:\n  ros__parameters:\n    tag_id: [[1,2],[3]]\n', [],
     ['params.yaml line 3 (tag_id: [[1,2],[3]]): rcl cannot read this parameter']),
    ('gyro_node', None, ['-p', 'tag_id:=[1'], ['-p tag_id:=[1: rcl cannot read this parameter']),
    # an empty list, which rclpy hands the node as None: before, a TypeError inside it
    ('gyro_node', None, ['-p', 'initial_heading:=[]'],
     ['parameter initial_heading: set to [] (no value), expected a float in [-6.28319, 6.28319]']),
    ('perception_node', None, ['-p', 'tag_id:=[]'], ['parameter tag_id', 'an integer in [-1, 586]']),
    ('controller_node', None, ['-p', 'Q:=[]'], ['parameter Q', 'a list of floats']),
    ('perception_node', None, ['-p', 'family:=tag99'], ["family: 'tag99' not available in pupil_apriltags"]),
    # a node's own section under its namespace: before, not checked
    ('gyro_node', '/robot:\n  gyro_node:\n    ros__parameters:\n      bias_durtion: 1.0\n', ['-r', '__ns:=/robot'],
     ['unknown parameter(s) bias_durtion;']),
    ('gyro_node', '/**/gyro_node:\n  ros__parameters:\n    bias_durtion: 1.0\n', ['-r', '__ns:=/robot'],
     ['unknown parameter(s) bias_durtion;']),
])
def test_a_bad_command_line_stops_the_node_with_one_line_naming_it(tmp_path, node, params, args, named):
    if params is not None:
        (tmp_path / 'params.yaml').write_text(params)
        args = [*args, '--params-file', str(tmp_path / 'params.yaml')]
    out = subprocess.run([node_executable(node), '--ros-args', *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1 and 'cannot start: ' in lines[0] and all(n in lines[0] for n in named), lines


@pytest.mark.parametrize('node, rule, value', [('gyro_node', 'bias_duration:=abc', '0.5'),
                                              ('gyro_node', 'bias_duration:=[]', '0.5'),
                                              ('perception_node', 'tag_id:=zero', '0'),
                                              ('controller_node', 'horizon:=15.0', '20')])
def test_an_override_ros_drops_for_its_type_stops_the_node(node, rule, value):
    """After config/sim.yaml, rcl dropped a -p NODE:NAME:=VALUE of another type than the file's without a word:
    the node ran on the file's value."""
    from gpmpc_ros.commands.loop import config_file

    args = ['--params-file', str(config_file('sim.yaml')), '-p', f'{node}:{rule}']
    out = subprocess.run([node_executable(node), '--ros-args', *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    lines = [line for line in out.stderr.splitlines() if 'cannot start: ' in line]
    assert len(lines) == 1 and f'-p {node}:{rule}: ROS 2 ignored it' in lines[0] and f'runs with {value}' in lines[0], \
        out.stderr


@pytest.mark.parametrize('node, args', [
    ('controller_node', ['-p', 'horizn:=5']),                                   # announces its scenario at start
    ('sim_robot_node', ['-p', 'initial_state:=[0.0, 0.01, 0.0, 0.0, 0.0]', '-p', 'frame_rat:=30.0']),  # warns
])
def test_a_node_refused_after_it_was_built_says_so_in_one_line(node, args):
    """Before, controller_node logged "gpmpc on the experiment parameters ..." above its refusal."""
    out = subprocess.run([node_executable(node), '--ros-args', *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and out.stderr.count('\n') == 1 and 'cannot start: unknown parameter' in out.stderr, \
        out.stderr


@pytest.mark.parametrize('make, name, expected', [
    (GyroNode, 'initial_heading', 'a float in [-6.28319, 6.28319]'),
    (PerceptionNode, 'tag_id', 'an integer in [-1, 586]'),
    (ControllerNode, 'horizon', 'an integer in [1, 200]'),
    (ControllerNode, 'R', 'a list of floats such as the default [0.003, 0.003]'),
    (ControllerNode, 'gp_keep', "one of ['informative', 'recent']"),
    (SimRobotNode, 'plant', "one of ['experiment', 'table1', 'ideal']"),
    (SimRobotNode, 'lockstep', 'true or false'),
])
def test_a_parameter_set_to_no_value_stops_the_node_naming_it(ros, make, name, expected):
    context, _, _ = ros
    with pytest.raises(ValueError, match=rf'^parameter {name}: set to \[\] \(no value\), expected ') as error:
        make(context=context, parameter_overrides=[Parameter(name)])   # what rcl makes of `-p name:=[]`
    assert str(error.value).endswith(expected)


@pytest.mark.parametrize('name, value, allowed', [
    ('b1', -1.0, 'Min: 0.0, Max: 1000000.0'), ('quantile', 11.0, 'Max: 10.0'), ('alpha', 0.0, 'Min: 1e-12'),
    ('lam', -0.5, 'Min: 0.0'), ('gp_budget', 0, 'Min: 1, Max: 2000'), ('filter_error_window', -1, 'Min: 0'),
])
def test_the_controllers_tuning_numbers_have_ranges(ros, name, value, allowed):
    context, _, _ = ros
    with pytest.raises(ParameterException, match=allowed):
        ControllerNode(context=context, parameter_overrides=[Parameter(name, value=value)])


# --- perception -----------------------------------------------------------------------------------------

class Sink(list):
    """Stands in for a publisher: keeps what is published."""

    def publish(self, msg):
        self.append(msg)


def test_perception_skips_an_image_of_another_size_than_its_camera_info(ros):
    context, _, _ = ros
    node = PerceptionNode(context=context)
    node._feature_pub = features = Sink()
    node._corners_pub = Sink()
    good, info = _image([0.5, 0.07, -math.pi / 6, 0.0, 0.0])
    half = _image([0.5, 0.07, -math.pi / 6, 0.0, 0.0])[0]
    half.height, half.width, half.step = 240, 320, 320 * 3
    half.data = np.frombuffer(bytes(good.data), np.uint8).reshape(480, 640, 3)[::2, ::2].tobytes()
    large = CameraInfo(**{**{f: getattr(info, f) for f in ('k', 'd', 'distortion_model')}, 'width': 1280, 'height': 720})
    node._on_info(info)
    node._on_image(half)          # before: feature (0.518, 0.236) for (0.500, 0.070)
    node._on_info(large)
    node._on_image(good)          # before: accepted silently
    assert features == []
    node._on_info(info)
    node._on_image(good)
    assert len(features) == 1 and (features[0].point.x, features[0].point.y) == pytest.approx((0.5, 0.07), abs=2e-3)
    node.destroy_node()


def test_controller_does_not_publish_a_command_whose_step_outlasted_the_timeout(ros, monkeypatch):
    """Cold solves with a loaded GP took 0.4-0.8 s: each command, for inputs older than the timeout,
    went out, and the watchdog zeroed it ~10 ms later."""
    context, _, _ = ros
    node = ControllerNode(context=context, parameter_overrides=[Parameter('horizon', value=10),
                                                                Parameter('kind', value='tmpc')])
    commands, diagnostics = Sink(), Sink()
    node._cmd_pub, node._stamped_pub, node._prediction_pub, node._diag_pub = commands, Sink(), Sink(), diagnostics
    controller = node._servo.controller
    solve = controller.step

    def slow_step(o, **options):
        time.sleep(0.3)     # > timeout 0.25 s
        return solve(o, **options)

    def frame(k):
        header = Header()
        header.stamp.sec, header.stamp.nanosec = stamp(1.0 + k / 30).values()
        node._on_heading(Vector3Stamped(header=header, vector=Vector3(z=-0.2)))
        node._on_odom(Odometry(header=header))
        feature = PointStamped(header=header)
        feature.point.x, feature.point.y = 0.3, 0.1
        node._on_feature(feature)
        return commands[-1]

    command = [frame(k) for k in range(3)][-1]
    assert command.linear.x or command.angular.z
    monkeypatch.setattr(controller, 'step', slow_step)
    command = frame(3)
    assert (command.linear.x, command.angular.z) == (0.0, 0.0)
    assert node._servo.counters.last_status.startswith('step ended with its feature older than')
    node.destroy_node()


def test_a_cold_solve_is_cut_by_its_own_budget_only():
    """`cold_solve_budget` bounds the cold solve the deadline exempts (0: all cold_start_iterations)."""
    config = ControllerConfig.experiment('gpmpc', horizon=10, cold_start_iterations=50)
    o = np.array([0.5, 0.07, -math.pi / 6, 0.0, 0.0])
    full, cut = Controller(config), Controller(dataclasses.replace(config, cold_solve_budget=1e-9))
    full.step(o, deadline=0.0)
    cut.step(o, deadline=0.0)
    assert full.stats['cold'] and full.stats['iterations'] > 1
    assert cut.stats['cold'] and cut.stats['iterations'] == 1


def test_perception_tag_id_cannot_be_set_at_run_time(ros):
    """It was accepted (and read back) but detection kept following the tag it started with."""
    context, _, _ = ros
    node = PerceptionNode(context=context)
    result = node.set_parameters([Parameter('tag_id', value=5)])[0]
    assert not result.successful and node.get_parameter('tag_id').value == 0
    node.destroy_node()


# --- controller: faults ---------------------------------------------------------------------------------

def _values(diagnostics):
    status = diagnostics[-1].status[0]
    return status, {kv.key: kv.value for kv in status.values}


def test_controller_node_stops_on_an_implausible_feature_reports_it_and_servos_on(ros):
    """One feature at 1e300: before, it was acted on and learnt, then every command was zero while the
    diagnostics said `servoing` (OK) with cost NaN."""
    context, _, _ = ros
    node = ControllerNode(context=context, parameter_overrides=[Parameter('horizon', value=10)])
    commands, diagnostics = Sink(), Sink()
    node._cmd_pub, node._stamped_pub, node._prediction_pub, node._diag_pub = commands, Sink(), Sink(), diagnostics

    def frame(k, x=0.3, y=0.1):
        header = Header()
        header.stamp.sec, header.stamp.nanosec = stamp(1.0 + k / 30).values()
        node._on_heading(Vector3Stamped(header=header, vector=Vector3(z=-0.2)))
        node._on_odom(Odometry(header=header))
        feature = PointStamped(header=header)
        feature.point.x, feature.point.y = x, y
        node._on_feature(feature)
        node._publish_diagnostics()
        return commands[-1], _values(diagnostics)

    for k in range(3):
        frame(k)
    command, (status, values) = frame(3, x=1e300, y=1e300)
    assert (command.linear.x, command.angular.z) == (0.0, 0.0)
    assert status.level == DiagnosticStatus.ERROR and values['status'].startswith('implausible state (feature x_i')
    for k in range(4, 8):
        command, (status, values) = frame(k)
    assert status.level == DiagnosticStatus.OK and values['status'] == 'servoing'
    assert command.linear.x or command.angular.z
    assert values['gp_size'] == '4' and values['skipped_transitions'] == '0' and values['cost'] != 'nan'
    node.destroy_node()


def test_controller_refuses_a_gp_file_that_is_a_directory(ros, tmp_path):
    """Before, it started and then logged an error at every save, leaving .partial files."""
    context, _, _ = ros
    with pytest.raises(ValueError, match='is a directory, expected a file name'):
        ControllerNode(context=context, parameter_overrides=[Parameter('gp_file', value=str(tmp_path))])


def test_controller_does_not_save_a_model_with_non_finite_values(ros, tmp_path):
    context, _, _ = ros
    gp_file = tmp_path / 'gp.npz'
    node = ControllerNode(context=context, parameter_overrides=[
        Parameter('horizon', value=5), Parameter('gp_file', value=str(gp_file)), Parameter('gp_save_period', value=0.0)])
    gp = node._servo.controller.gp
    gp.add(np.zeros(7), np.full(5, 1e-3))
    gp._Y[0, 0] = np.nan
    assert not node._save_gp()
    assert list(tmp_path.iterdir()) == []
    node.destroy_node()


# --- run-time use_sim_time, stamps, start in view --------------------------------------------------------

@pytest.mark.parametrize('make, overrides, value, reason', [
    (ControllerNode, [Parameter('kind', value='tmpc')], True, 'restart controller_node with -p use_sim_time:=true'),
    (ControllerNode, [Parameter('kind', value='tmpc'), Parameter('use_sim_time', value=True)], False,
     'restart controller_node with -p use_sim_time:=false'),
    (SimRobotNode, [], True, 'it is the clock'),
    (PerceptionNode, [], True, 'restart perception_node with -p use_sim_time:=true'),
    (GyroNode, [], True, 'restart gyro_node with -p use_sim_time:=true'),
])
def test_use_sim_time_cannot_be_set_at_run_time(ros, make, overrides, value, reason):
    """Accepted before: the controller's stale-input stops went off (ROS time frozen at 0 without
    /clock, its /clock watch built at start only), and the sim stopped publishing without a word."""
    context, _, _ = ros
    node = make(context=context, parameter_overrides=overrides)
    was = node.get_parameter('use_sim_time').value
    description = node.describe_parameter('use_sim_time').description   # rclpy's own has none
    assert description.startswith('[bool] ') and ('fixed at start' in description or 'must stay false' in description)
    result = node.set_parameters([Parameter('use_sim_time', value=value)])[0]
    assert not result.successful and reason in result.reason
    assert node.get_parameter('use_sim_time').value is was and node.get_clock().ros_time_is_active is was
    node.destroy_node()


def test_controller_stops_on_a_heading_stamped_long_before_the_feature(ros):
    """Received at once, a heading stamped 1.5 s before its frame (a stalled controller's queue) was servoed on."""
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[Parameter('kind', value='tmpc')]))
    commands = collect(probe, TwistStamped, 'gpmpc/command')
    inputs = controller_inputs(executor, probe)
    for k, lag in enumerate([0.0, 0.0, 0.0, 1.5]):   # frame 0: the heading stream's first ('no heading yet')
        t = 10.0 + k / 30
        send_frame(executor, inputs, t, input_t=t - lag)
        assert spin_until(executor, lambda: len(commands) > k)
    assert abs(commands[2].twist.linear.x) + abs(commands[2].twist.angular.z) > 0, 'never servoed'
    assert (commands[3].twist.linear.x, commands[3].twist.angular.z) == (0.0, 0.0)


@pytest.mark.parametrize('name, value', [
    ('initial_state', [5.0, 0.07, 0.0, 0.0, 0.0]),   # accepted before: no feature could ever come
    ('initial_state', [-0.6, 0.1, 0.0, 0.0, 0.0]),
    ('initial_state', [0.0, 0.45, 0.0, 0.0, 0.0]),
    ('initial_state', [0.5, -0.07, 0.0, 0.0, 0.0]),   # behind the camera
    ('task_starts', [0.3, 0.08, 0.9, 0.1]),
])
def test_sim_refuses_a_start_outside_the_image_naming_the_range(ros, name, value):
    context, _, _ = ros
    with pytest.raises(ValueError, match=rf'^parameter {name}: .* outside the 640x480 image, expected '
                                         r'x_i in \[-0.516, 0.5358\] and y_i in \(0, 0.4022\]'):
        SimRobotNode(context=context, parameter_overrides=[Parameter(name, value=value)])


# --- command lines: -p rules a params file prevails over, files naming other nodes ----------------------

def _node_reads(args, node, names):
    """What rclpy hands a root node named `node` for parameters `names` under the command line `args`."""
    from rcl_interfaces.msg import ParameterDescriptor

    context = rclpy.Context()
    rclpy.init(args=['x', '--ros-args', *args], context=context)
    try:
        probe = Node(node, context=context)
        values = {n: (probe.get_parameter(n) if probe.has_parameter(n) else   # use_sim_time: rclpy's own
                      probe.declare_parameter(n, descriptor=ParameterDescriptor(dynamic_typing=True))).value
                  for n in names}
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    return values


def _rules(args):
    """(rule, parameter, value as rcl reads it: YAML) of each `-p [NODE:]NAME:=VALUE` of `args`."""
    import yaml
    return [(rule, rule.split(':=', 1)[0].rpartition(':')[2], yaml.safe_load(rule.split(':=', 1)[1]))
            for flag, rule in zip(args, args[1:]) if flag == '-p']


def _ignored(args, node):
    """The rules of `args` that rclpy does not apply to the root node `node`."""
    read = _node_reads(args, node, {name for _, name, _ in _rules(args)})
    return [rule for rule, name, value in _rules(args) if read[name] != value]


SECTIONS = {'own.yaml': 'ctl:\n  ros__parameters:\n    a: 1\n',
            'shared_first.yaml': '/**:\n  ros__parameters:\n    b: 1\nctl:\n  ros__parameters:\n    a: 1\n',
            'slash.yaml': '/ctl:\n  ros__parameters:\n    a: 1\n',
            'wildcard.yaml': '/**:\n  ros__parameters:\n    a: 1\n',
            'any_ns.yaml': '/**/ctl:\n  ros__parameters:\n    a: 1\n',
            'empty_shared.yaml': '/**:\n  ros__parameters: {}\nctl:\n  ros__parameters:\n    a: 1\n'}


@pytest.mark.parametrize('node, args', [
    # config/sim.yaml's documented lines before: report_calibration and gp_refit stayed as the file set them
    ('gyro_node', ['--params-file', '{config}', '-p', 'use_sim_time:=true', '-p', 'report_calibration:=true']),
    ('controller_node', ['--params-file', '{config}', '-p', 'gp_refit:=background', '-p', 'wait_for_stamps:=false']),
    ('gyro_node', ['--params-file', '{config}', '-p', 'gyro_node:report_calibration:=true']),
    ('gyro_node', ['-p', 'gyro_node:report_calibration:=true', '--params-file', '{config}']),   # the file's
    ('ctl', ['--params-file', '{tmp}/shared_first.yaml', '-p', 'a:=2']),
    ('ctl', ['-p', 'a:=2', '--params-file', '{tmp}/shared_first.yaml']),
    ('ctl', ['--params-file', '{tmp}/shared_first.yaml', '-p', 'ctl:a:=2']),
    ('ctl', ['-p', 'ctl:a:=2', '--params-file', '{tmp}/own.yaml']),
    ('ctl', ['--params-file', '{tmp}/own.yaml', '-p', 'a:=2']),   # applied: '/**' named after the node's section
    ('ctl', ['-p', 'b:=3', '--params-file', '{tmp}/own.yaml', '-p', 'a:=2']),
    ('ctl', ['--params-file', '{tmp}/slash.yaml', '-p', 'a:=2']),
    ('ctl', ['--params-file', '{tmp}/any_ns.yaml', '-p', 'a:=2']),
    ('ctl', ['-p', 'a:=2', '--params-file', '{tmp}/wildcard.yaml']),
    ('ctl', ['--params-file', '{tmp}/wildcard.yaml', '-p', 'a:=2']),
    ('ctl', ['--params-file', '{tmp}/empty_shared.yaml', '-p', 'a:=2']),   # an empty section is named too
])
def test_shadowed_overrides_are_the_p_rules_rclpy_ignores(tmp_path, node, args):
    from gpmpc_ros.commands.loop import config_file
    from gpmpc_ros.io.config import RosArguments

    for name, text in SECTIONS.items():
        (tmp_path / name).write_text(text)
    args = [a.format(config=config_file('sim.yaml'), tmp=tmp_path) for a in args]
    named = RosArguments(['x', '--ros-args', *args]).shadowed_overrides(f'/{node}')
    assert [rule for rule, _, _ in _rules(args) if any(s.startswith(f'-p {rule}: ') for s in named)] == \
        _ignored(args, node)


def _documented_lines():
    """(node, --ros-args arguments) of the command lines in config/*.yaml's comments, continuations joined."""
    import re
    import shlex

    from gpmpc_ros.commands.loop import config_file

    lines = []
    for name in ('sim.yaml', 'turtlebot2.yaml'):
        text = re.sub(r'\\\n#\s*', ' ', config_file(name).read_text())
        lines += [shlex.split(line.split('#', 1)[1].replace('ros2 run gpmpc_ros ', '')) for line in text.splitlines()
                  if re.match(r'#\s+(ros2 run gpmpc_ros )?\w+_node\s+--ros-args', line)]
    return [(line[0], line[2:]) for line in lines]


@pytest.mark.parametrize('node, args', _documented_lines(), ids=lambda v: v if isinstance(v, str) else ' '.join(v))
def test_the_documented_command_lines_set_what_they_say(node, args, monkeypatch):
    from gpmpc_ros.commands.loop import config_file
    from gpmpc_ros.io.config import RosArguments

    monkeypatch.chdir(config_file('sim.yaml').parent.parent)   # they are run at the repository root
    argv = [node, '--ros-args', *args]
    ros_arguments = RosArguments(argv)
    assert ros_arguments.shadowed_overrides(f'/{node}') == [] and ros_arguments.files_without_section(f'/{node}') == []
    assert _ignored(args, node) == []


def test_the_config_files_document_p_overrides():
    assert sum('-p' in args for _, args in _documented_lines()) >= 5


@pytest.mark.parametrize('node, config, args, named', [
    ('gyro_node', 'sim.yaml', ['-p', 'report_calibration:=true'],
     ["-p report_calibration:=true: ROS 2 ignores it, {config}'s section gyro_node sets report_calibration",
      'write -p gyro_node:report_calibration:=true after --params-file {config}']),
    ('perception_node', 'turtlebot2.yaml', ['-p', 'quad_decimate:=0.0'],    # an invalid value started before
     ['-p quad_decimate:=0.0: ROS 2 ignores it', 'write -p perception_node:quad_decimate:=0.0 after']),
    ('perception_node', 'turtlebot2.yaml', ['-p', 'perception_node:tag_id:=3', 'before'],
     ['-p perception_node:tag_id:=3: ROS 2 ignores it', 'write -p perception_node:tag_id:=3 after']),
])
def test_a_p_rule_a_params_file_prevails_over_stops_the_node_naming_it(node, config, args, named):
    from gpmpc_ros.commands.loop import config_file

    path = str(config_file(config))
    args = [*args[:-1], '--params-file', path] if args[-1] == 'before' else ['--params-file', path, *args]
    try:   # before, the node started and stayed up
        out = subprocess.run([node_executable(node), '--ros-args', *args], capture_output=True, text=True,
                             timeout=60)
    except subprocess.TimeoutExpired as started:
        pytest.fail(f'the node started: {started.stderr}')
    assert out.returncode == 1, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1 and 'cannot start: ' in lines[0], lines
    assert all(n.format(config=path) in lines[0] for n in named), lines


def test_a_params_file_without_a_section_for_the_node_is_named_at_start(tmp_path):
    params = tmp_path / 'typo.yaml'
    params.write_text('/**:\n  ros__parameters:\n    use_sim_time: false\n'
                      'gyro_nod:\n  ros__parameters:\n    bias_duration: 1.0\n')
    node = subprocess.Popen([node_executable('gyro_node'), '--ros-args', '--params-file', str(params)],
                            stderr=subprocess.PIPE, text=True)
    import select

    lines, end = [], time.monotonic() + 60.0
    try:
        while not any('no section' in line for line in lines) and time.monotonic() < end:
            if select.select([node.stderr], [], [], 1.0)[0]:
                lines.append(node.stderr.readline())
        node.send_signal(signal.SIGINT)
        node.communicate(timeout=30)
    finally:
        node.kill()
    line = ''.join(lines)
    assert f'{params} has no section for /gyro_node (its sections: /**, gyro_nod)' in line, line
    assert node.returncode == 0


# --- perception: a frame of another size ----------------------------------------------------------------

def test_perception_serves_on_after_a_frame_of_another_size(ros, monkeypatch):
    """After one 1280x720 frame every 640x480 frame was skipped ('grey: ... got shape (295, 0)') for good."""
    from gpmpc_ros.perception.render import TagRenderer, tag_corners

    context, _, _ = ros
    node = PerceptionNode(context=context)
    node._feature_pub = features = Sink()
    node._corners_pub = Sink()
    warnings = []
    monkeypatch.setattr(node, 'get_logger', lambda: type('Logger', (), {
        'warning': lambda self, text, **_: warnings.append(text), 'info': lambda self, text, **_: None})())
    hd = dict(fx=910.0, fy=910.0, cx=640.0, cy=360.0, width=1280, height=720)   # a D435's 1280x720 profile
    corners = tag_corners(np.array([-0.4, 0.03, 1.0]), size=0.16, facing=np.array([0.0, 0.0, -1.0]),
                          up=np.array([0.0, 1.0, 0.0]))    # u ~ 1000 px: beyond a 640x480 frame
    large = Image(**array_to_image(TagRenderer(**hd, tag_id=0).render(corners)))
    large.header.stamp.sec = 2
    large_info = CameraInfo(k=[hd['fx'], 0.0, hd['cx'], 0.0, hd['fy'], hd['cy'], 0.0, 0.0, 1.0], width=1280,
                            height=720)
    good, info = _image([0.5, 0.07, -math.pi / 6, 0.0, 0.0])
    for image, camera_info in [(good, info), (large, large_info), (good, info), (good, info)]:
        node._on_info(camera_info)
        node._on_image(image)
    assert len(features) == 4 and features[-1].point.x == pytest.approx(0.5, abs=2e-3)
    assert warnings == [f'image size changed from {a} to {b} px: the tag search starts again on the whole frame'
                        for a, b in (('640x480', '1280x720'), ('1280x720', '640x480'))]
    node.destroy_node()


# --- defects of tester G: real-time steps, still periods, atomic requests, start and CameraInfo checks ------

def _logged(monkeypatch, node):
    """The node's warnings, kept (info dropped)."""
    warnings = []
    monkeypatch.setattr(node, 'get_logger', lambda: type('Logger', (), {
        'warning': lambda self, text, **_: warnings.append(text), 'info': lambda self, text, **_: None})())
    return warnings


@pytest.mark.parametrize('periods, stepped', [(1, 1), (2, 2), (3, 3), (10, 4)])
def test_sim_real_time_moves_the_plant_by_the_time_between_stamps(ros, monkeypatch, periods, stepped):
    """A fixed 1/frame_rate step under wall-time stamps: at 93 of 120 fps the robot moved at 77 % of its command,
    and the gyro's heading ran 0.65 rad ahead of the true yaw in 6 s."""
    from types import SimpleNamespace

    context, _, _ = ros
    node = SimRobotNode(context=context, parameter_overrides=[Parameter('plant', value='ideal'),
                                                              Parameter('lockstep', value=False)])
    for name in ('_image_pub', '_info_pub', '_imu_pub', '_odom_pub', '_truth_pub', '_true_feature_pub'):
        setattr(node, name, Sink())
    warnings = _logged(monkeypatch, node)
    node._advance()                                   # frame 0: the start, at the first tick
    start_ns, period_ns = node._sim_ns, node._period_ns
    node._cmd, node._cmd_ns = np.array([0.0, 0.3]), start_ns
    yaw = node._sim.plant.pose[2]
    now_ns = start_ns + periods * period_ns
    monkeypatch.setattr(node, 'get_clock', lambda: SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=now_ns)))
    node._advance()
    assert node._sim.plant.pose[2] - yaw == pytest.approx(0.3 * stepped * period_ns / 1e9, rel=1e-9)
    imu_msg = node._imu_pub[-1]
    assert imu_msg.header.stamp.sec * 10**9 + imu_msg.header.stamp.nanosec == now_ns
    assert len(warnings) == (periods > 2) and all('after the previous one' in w for w in warnings)


def test_sim_applies_nothing_of_a_parameter_request_it_refuses(ros):
    """task_period 0.5 was applied (the robot teleported every 0.5 s) although the request was refused."""
    context, _, _ = ros
    node = SimRobotNode(context=context)
    result = node.set_parameters_atomically([Parameter('task_period', value=0.5), Parameter('mute', value='bogus')])
    assert not result.successful and 'bogus' in result.reason
    assert node._task_period_ns == 0 and node.get_parameter('task_period').value == 0.0 and not node._muted
    assert node.set_parameters_atomically([Parameter('task_period', value=0.5),
                                           Parameter('mute', value='camera')]).successful
    assert node._task_period_ns == 500_000_000 and node._muted == {'camera'}
    node.destroy_node()


@pytest.mark.parametrize('overrides, message', [
    ({'initial_state': [0.53, 0.07, 0.0, 0.0, 0.0]},    # a corner out of the image
     r'^parameter initial_state: from \[x_i, y_i\] = \[0.53, 0.07\] at theta 0 rad the tag \(tag_size 0.16 m\) is '
     r'not wholly in the 640x480 image \(corners at .* px\), expected its corners in \[0, 639\] x \[0, 479\] px$'),
    ({'initial_state': [0.5, 0.4, 0.0, 0.0, 0.0]}, r'^parameter initial_state: .* not wholly in the 640x480 image'),
    ({'tag_size': 1.5}, r'^parameter initial_state: .* the tag \(tag_size 1.5 m\) is not wholly in'),
    ({'initial_state': [0.5, 0.07, math.nan, 0.0, 0.0]},   # was "o0 must be 5 finite numbers ..., got array(...)"
     r'^parameter initial_state: non-finite entries in \[0.5, 0.07, nan, 0.0, 0.0\]$'),
    ({'initial_state': [0.5, 0.07, 1e300, 0.0, 0.0]}, r'^parameter initial_state: theta \[rad\] = 1e\+300 beyond ±6.28319$'),
    ({'initial_state': [0.5, 0.07, 0.0, 50.0, 0.0]},
     r'^parameter initial_state: o0\[3\] \(v0\) = 50 m/s: no command sustains it: .* <= scale \* saturation = 0.7 m/s$'),
    ({'initial_state': [0.5, 0.07, 0.0, 0.0, 500.0]}, r'^parameter initial_state: w \[rad/s\] = 500 beyond ±100$'),
    ({'task_starts': [0.3, 0.08, 0.53, 0.07]}, r'^parameter task_starts: from \[x_i, y_i\] = \[0.53, 0.07\] .* not wholly'),
    ({'task_starts': [0.3, math.inf]}, r'^parameter task_starts: non-finite entries in \[0.3, inf\]$'),
])
def test_sim_refuses_a_start_its_tag_cannot_be_detected_from_naming_it(ros, overrides, message):
    """Each was accepted: no feature, no command, the robot at rest for good (or an internal name, `o0`)."""
    context, _, _ = ros
    with pytest.raises(ValueError, match=message):
        SimRobotNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


@pytest.mark.parametrize('name, starts, warned', [
    ('initial_state', [[0.0, 0.01, 0.0, 0.0, 0.0]], [r'\[0, 0.01\] .* \(tag_size 0.16 m, 20 m away\) is 4.8 px across']),
    ('task_starts', [[0.3, 0.08, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0, 0.0]], [r'\[0, 0.01\] .* px across, below the 16']),
    ('initial_state', [[0.5, 0.07, 0.0, 0.0, 0.0]], []),
])
def test_a_start_whose_tag_is_too_small_to_detect_is_warned_of(name, starts, warned):
    """A tag in view but too small for perception's quad_decimate 2 is a warning (a sim tested alone in a small
    image has its use for it); a tag not wholly in view stops the sim (above)."""
    sim = SimRobot(PlantConfig.experiment(), np.array(starts[0], float), tag_size=0.16, tag_id=0,
                   intrinsics=tuple(PAPER_INTRINSICS.values()))
    found = check_tag_views(name, sim, np.array(starts, float))
    assert len(found) == len(warned) and all(re.search(w, f) for w, f in zip(warned, found)), found


@pytest.mark.parametrize('family, tag_id, last', [('tagStandard41h12', 1000, None), ('tag16h5', 29, None),
                                                  ('tag16h5', 100, 29), ('tag36h11', 587, 586)])
def test_perception_tag_id_range_follows_the_family(ros, family, tag_id, last):
    """tagStandard41h12's id 1000 was refused as beyond 586; tag16h5's 100, which it never has, was taken."""
    context, _, _ = ros
    overrides = [Parameter('family', value=family), Parameter('tag_id', value=tag_id)]
    if last is None:
        PerceptionNode(context=context, parameter_overrides=overrides).destroy_node()
        return
    with pytest.raises(ValueError, match=rf'^parameter tag_id out of range: {family} has ids 0 to {last}, expected '
                                         rf'an integer in \[-1, {last}\]'):
        PerceptionNode(context=context, parameter_overrides=overrides)


@pytest.mark.parametrize('binning, roi', [(2, (0, 0, 0, 0)), (1, (320, 160, 640, 480)), (2, (320, 160, 640, 480))])
def test_perception_maps_a_binned_or_cropped_image_to_its_full_resolution_camera_info(ros, binning, roi):
    """REP 104: a binning 2 CameraInfo skipped every frame ('image is 640x480 px, its camera_info 1280x960'),
    an roi gave no feature."""
    from sensor_msgs.msg import RegionOfInterest

    context, _, _ = ros
    node = PerceptionNode(context=context)
    node._feature_pub = features = Sink()
    node._corners_pub = Sink()
    full = (1215.0, 1212.4, 651.0, 487.6)
    sim = SimRobot(PlantConfig.ideal(), np.array([0.1, 0.15, 0.0, 0.0, 0.0]), tag_size=0.16, tag_id=0,
                   intrinsics=full, width=1280, height=960)
    x, y, w, h = roi if any(roi) else (0, 0, 1280, 960)
    pixels = sim.image()[y:y + h, x:x + w].astype(float)
    pixels = pixels.reshape(h // binning, binning, w // binning, binning, 3).mean(axis=(1, 3)).round()
    info = CameraInfo(**sim.camera_info(), binning_x=binning, binning_y=binning,
                      roi=RegionOfInterest(x_offset=roi[0], y_offset=roi[1], width=roi[2], height=roi[3]))
    node._on_info(info)
    image = Image(**array_to_image(pixels.astype(np.uint8)))
    image.header.stamp.sec = 1
    node._on_image(image)
    assert len(features) == 1
    assert (features[0].point.x, features[0].point.y) == pytest.approx((0.1, 0.15), abs=2e-3)
    node.destroy_node()


@pytest.mark.parametrize('report', [False, True])
def test_gyro_refuses_a_still_period_with_motion_and_starts_it_again(ros, monkeypatch, report):
    """A turn during the still period became the bias: the standing robot's heading then turned, unwarned."""
    context, _, _ = ros
    node = GyroNode(context=context, parameter_overrides=[
        Parameter('initial_heading', value=0.0), Parameter('bias_duration', value=0.1),
        Parameter('report_calibration', value=report)])
    node._pub = headings = Sink()
    warnings = _logged(monkeypatch, node)
    for k, rate in enumerate([0.3] * 4 + [0.0] * 4):   # turning 1.00-1.12 s (refused at 1.12), then standing
        node._on_imu(imu(1.0 + 0.04 * k, rate))
    z = [h.vector.z for h in headings]
    assert len(z) == (8 if report else 1) and all(math.isnan(v) for v in z[:-1]) and z[-1] == 0.0
    assert len(warnings) == 1 and warnings[0].startswith('gyro bias not estimated: still period refused: its '
                                                         'samples have mean 0.3000 rad/s')
    node.destroy_node()
