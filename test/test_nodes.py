"""The nodes in-process with rclpy: known input → expected output; bad input → skipped, node alive."""
import math
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PointStamped, Twist, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, Imu

from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.nodes.common import COMMAND_QOS, SENSOR_QOS, STATE_QOS
from gpmpc_ros.nodes.controller_node import ControllerNode
from gpmpc_ros.nodes.gyro_node import GyroNode
from gpmpc_ros.nodes.perception_node import PerceptionNode
from gpmpc_ros.nodes.sim import SimRobot
from gpmpc_ros.perception.image import array_to_image

INTRINSICS = (607.5, 606.2, 325.5, 243.8)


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


def spin_until(executor, condition, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
    return condition()


def collect(probe, msg_type, topic, qos=STATE_QOS):
    received = []
    probe.create_subscription(msg_type, topic, received.append, qos)
    return received


def connected(executor, publisher):
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0), 'no subscriber matched'


def stamp(t):
    sec = int(t)
    return {'sec': sec, 'nanosec': int(round((t - sec) * 1e9))}


def imu(t, rate):
    msg = Imu()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp(t).values()
    msg.angular_velocity.z = rate
    return msg


def test_gyro_integrates_and_skips_bad_samples(ros):
    context, executor, probe = ros
    executor.add_node(GyroNode(context=context, parameter_overrides=[
        Parameter('initial_heading', value=-math.pi / 6), Parameter('bias_duration', value=0.0)]))
    headings = collect(probe, Vector3Stamped, 'gpmpc/heading')
    pub = probe.create_publisher(Imu, 'imu', SENSOR_QOS)
    connected(executor, pub)
    samples = [imu(1.0, 0.0), imu(1.1, 0.5), imu(1.05, 9.0),        # out of order: skipped
               imu(1.2, math.nan), imu(1.3, 0.5)]                    # NaN: skipped, then 0.2 s at 0.5
    for msg in samples:
        pub.publish(msg)
        spin_until(executor, lambda: False, 0.05)
    assert spin_until(executor, lambda: len(headings) >= 3)
    assert [h.vector.z for h in headings] == pytest.approx([-math.pi / 6, -math.pi / 6 + 0.05, -math.pi / 6 + 0.15])
    assert headings[-1].header.stamp.sec == 1 and headings[-1].header.stamp.nanosec == 300_000_000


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
    return msg


@pytest.mark.parametrize('bad', ['encoding', 'truncated', 'step'])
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


def test_controller_stops_on_stale_input_and_nan(ros):
    context, executor, probe = ros
    executor.add_node(ControllerNode(context=context, parameter_overrides=[
        Parameter('kind', value='tmpc'), Parameter('timeout', value=0.25)]))
    commands = collect(probe, Twist, 'cmd_vel', COMMAND_QOS)
    feature_pub = probe.create_publisher(PointStamped, 'gpmpc/feature', STATE_QOS)
    heading_pub = probe.create_publisher(Vector3Stamped, 'gpmpc/heading', STATE_QOS)
    odom_pub = probe.create_publisher(Odometry, 'odom', STATE_QOS)
    for pub in (feature_pub, heading_pub, odom_pub):
        connected(executor, pub)

    def send(k, x=0.5, y=0.07):
        t = 1.0 + k / 30
        heading = Vector3Stamped()
        heading.vector.z = -math.pi / 6
        heading_pub.publish(heading)
        odom_pub.publish(Odometry())
        feature = PointStamped()
        feature.header.stamp.sec, feature.header.stamp.nanosec = stamp(t).values()
        feature.point.x, feature.point.y = x, y
        feature_pub.publish(feature)

    for k in range(5):
        send(k)
        assert spin_until(executor, lambda: len(commands) > k)
    assert any(abs(c.linear.x) + abs(c.angular.z) > 0 for c in commands), 'never servoed'
    cut = time.monotonic()
    assert spin_until(executor, lambda: commands[-1].linear.x == 0.0 and commands[-1].angular.z == 0.0, 2.0)
    assert time.monotonic() - cut < 0.25 + 0.2  # timeout plus a watchdog period and scheduling slack
    n = len(commands)
    send(10, x=math.nan)
    assert spin_until(executor, lambda: len(commands) > n)
    assert (commands[-1].linear.x, commands[-1].angular.z) == (0.0, 0.0)
