"""Fuzzed messages into each node's real callbacks (hypothesis), then one good message.

Each node is built once per test with rclpy (no executor, no DDS traffic): the subscription
callbacks are called directly with generated messages and the publishers are replaced by sinks,
so every message the node publishes during the fuzz is checked too. A callback that raises fails
the test (hypothesis shrinks it to the smallest message that does); afterwards a good message must
give the right output. `GPMPC_FUZZ_EXAMPLES` sets the number of generated messages per node
(default `DEFAULT_EXAMPLES`; docs/reliability_fuzz.md quotes the 10 000 run).
"""
import math
import os
from array import array

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, Twist, TwistStamped, Vector3Stamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, Imu
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.messages import ns_to_stamp
from gpmpc_ros.nodes.controller_node import ControllerNode
from gpmpc_ros.nodes.gyro_node import GyroNode
from gpmpc_ros.nodes.perception_node import PerceptionNode
from gpmpc_ros.nodes.sim_robot_node import SimRobotNode
from gpmpc_ros.perception.image import ENCODINGS, array_to_image
from gpmpc_ros.perception.render import PAPER_INTRINSICS
from gpmpc_ros.perception.tags import TagDetector
from gpmpc_ros.robot.sim import SimRobot

DEFAULT_EXAMPLES = 1500
EXAMPLES = int(os.environ.get('GPMPC_FUZZ_EXAMPLES', DEFAULT_EXAMPLES))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
INTRINSICS = tuple(PAPER_INTRINSICS.values())
#: Fuzzed seconds stay below this, so a good message stamped after it is a new one.
FUZZ_SEC_MAX = 2**31 - 100
GOOD_SEC = 2**31 - 50
#: messages fed / survived per node, for docs/reliability_fuzz.md (printed with -s)
TALLY = {}

# --- strategies ----------------------------------------------------------------------------------------

weird_floats = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300])
floats = st.one_of(st.floats(-2.0, 2.0), weird_floats, st.floats(allow_nan=True, allow_infinity=True))
stamps = st.builds(
    lambda sec, nanosec: Time(sec=sec, nanosec=nanosec),
    st.one_of(st.integers(0, 3), st.integers(-2**31, FUZZ_SEC_MAX)),  # 0..3 s: duplicates, going back
    st.one_of(st.integers(0, 999_999_999), st.integers(0, 2**32 - 1)))


class Sink(list):
    """Stands in for a publisher: keeps what is published."""

    def publish(self, msg):
        self.append(msg)


def _sinks(node, *names):
    for name in names:
        setattr(node, name, Sink())
    return [getattr(node, name) for name in names]


def _feed(name, callback, msg):
    """Call one callback; count it in the tally (survived only if it returned)."""
    tally = TALLY.setdefault(name, [0, 0])
    tally[1] += 1
    callback(msg)
    tally[0] += 1


def _good_stamp(offset_s=0.0):
    sec, nanosec = ns_to_stamp(int((GOOD_SEC + offset_s) * 1e9))
    return Time(sec=sec, nanosec=nanosec)


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def make_node(context):
    nodes = []

    def make(cls, **params):
        node = cls(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.destroy_node()


def _finite(*values):
    return all(math.isfinite(v) for v in values)


# --- perception_node ----------------------------------------------------------------------------------

def _rendered(o=(0.1, 0.15, 0.0, 0.0, 0.0)):
    sim = SimRobot(PlantConfig.ideal(), np.array(o, float), tag_size=0.16, tag_id=0, intrinsics=INTRINSICS)
    return Image(**array_to_image(sim.image())), CameraInfo(**sim.camera_info())


GOOD_IMAGE, GOOD_INFO = _rendered()
BYTES_PER_PIXEL = {name: channels * np.dtype(dtype).itemsize for name, (channels, dtype, _) in ENCODINGS.items()}


@st.composite
def images(draw):
    stamp = draw(stamps)
    if draw(st.integers(0, 19)) == 0:  # the tag, with a fuzzed stamp: exercises detection and publishing
        return Image(header=Header(stamp=stamp), height=GOOD_IMAGE.height,
                     width=GOOD_IMAGE.width, encoding=GOOD_IMAGE.encoding, step=GOOD_IMAGE.step,
                     data=GOOD_IMAGE.data)
    encoding = draw(st.one_of(st.sampled_from(sorted(ENCODINGS)),
                              st.sampled_from(['yuv422', 'bayer_rggb8', '16UC1', '32FC1', 'RGB8', '']),
                              st.text(max_size=8)))
    height = draw(st.one_of(st.integers(0, 40), st.sampled_from([2**31, 2**32 - 1])))
    width = draw(st.one_of(st.integers(0, 40), st.sampled_from([2**31, 2**32 - 1])))
    row = width * BYTES_PER_PIXEL.get(encoding, 3)
    step = draw(st.one_of(st.just(row), st.integers(row, row + 8), st.integers(0, 200), st.just(2**32 - 1)))
    step = min(step, 2**32 - 1)
    size = step * height if step * height <= 20_000 and draw(st.booleans()) else draw(st.integers(0, 5000))
    data = array('B', np.random.default_rng(draw(st.integers(0, 2**16))).bytes(size))
    return Image(header=Header(stamp=stamp), height=height, width=width, encoding=encoding,
                 step=step, is_bigendian=draw(st.integers(0, 255)), data=data)


@st.composite
def camera_infos(draw):
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return CameraInfo()  # empty: all-zero K
    if kind == 1:
        k = draw(st.lists(floats, min_size=9, max_size=9))
    else:
        fx, fy, cx, cy = (draw(floats) for _ in range(4))
        k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    d = draw(st.one_of(st.just([]), st.lists(st.one_of(st.floats(-0.5, 0.5), floats), max_size=15)))
    model = draw(st.sampled_from(['plumb_bob', 'rational_polynomial', 'equidistant', '', 'fisheye']))
    # often the tag image's size: perception skips images of another size than their camera_info's
    width, height = draw(st.one_of(st.just((GOOD_INFO.width, GOOD_INFO.height)),
                                   st.tuples(st.integers(0, 5000), st.integers(0, 5000))))
    return CameraInfo(k=k, d=d, distortion_model=model, width=width, height=height)


def test_perception_node_survives_fuzz_then_finds_the_tag(make_node):
    node = make_node(PerceptionNode)
    features, corners = _sinks(node, '_feature_pub', '_corners_pub')

    @FUZZ
    @given(st.one_of(images(), camera_infos()))
    def fuzz(msg):
        n = len(features)
        _feed('perception_node', node._on_image if isinstance(msg, Image) else node._on_info, msg)
        assert all(_finite(f.point.x, f.point.y) for f in features[n:])
        assert all(len(c.polygon.points) == 4 and all(_finite(p.x, p.y) for p in c.polygon.points)
                   for c in corners[n:])

    fuzz()
    fuzz_features = len(features)
    features.clear()
    node._on_info(GOOD_INFO)
    good = Image(header=Header(stamp=_good_stamp()), height=GOOD_IMAGE.height,
                 width=GOOD_IMAGE.width, encoding=GOOD_IMAGE.encoding, step=GOOD_IMAGE.step, data=GOOD_IMAGE.data)
    node._on_image(good)
    assert len(features) == 1
    assert (features[0].point.x, features[0].point.y) == pytest.approx((0.1, 0.15), abs=1e-3)
    assert features[0].header.stamp == good.header.stamp
    print(f'\nfuzz perception_node: {TALLY["perception_node"][0]} / {TALLY["perception_node"][1]} survived, {fuzz_features} features published')


@pytest.mark.parametrize('decimate', [1.0, 2.0, 8.0])
@pytest.mark.parametrize('shape', [(1, 1), (1, 640), (480, 2), (4, 4), (16, 33)])
def test_detector_finds_nothing_in_tiny_images(decimate, shape):
    """The AprilTag library segfaulted on these (found by the fuzz above)."""
    noise = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    assert len(TagDetector(quad_decimate=decimate).detect(noise)) == 0


# --- gyro_node ----------------------------------------------------------------------------------------

def _imu(stamp, rate, x=0.0, y=0.0):
    msg = Imu()
    msg.header.stamp = stamp
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = x, y, rate
    return msg


def test_gyro_node_survives_fuzz_then_integrates(make_node):
    initial = -math.pi / 6
    node = make_node(GyroNode, initial_heading=initial, bias_duration=0.0)
    (headings,) = _sinks(node, '_pub')

    @FUZZ
    @given(st.one_of(st.builds(_imu, stamps, floats, floats, floats), st.just('reset')))
    def fuzz(msg):
        n = len(headings)
        if msg == 'reset':
            _feed('gyro_node', lambda _: node._on_reset(Trigger.Request(), Trigger.Response()), None)
        else:
            _feed('gyro_node', node._on_imu, msg)
        assert all(_finite(h.vector.z) for h in headings[n:])

    fuzz()
    node._on_reset(Trigger.Request(), Trigger.Response())
    headings.clear()
    for k in range(3):  # the first restarts the integration (a jump from the fuzzed stamps)
        node._on_imu(_imu(_good_stamp(0.1 * k), 0.5))
    assert [h.vector.z for h in headings[-2:]] == pytest.approx([initial + 0.05, initial + 0.1])
    assert headings[-1].header.stamp == _good_stamp(0.2)
    print(f'\nfuzz gyro_node: {TALLY["gyro_node"][0]} / {TALLY["gyro_node"][1]} survived')


# --- controller_node ----------------------------------------------------------------------------------

def _feature(stamp, x, y):
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.point.x, msg.point.y = x, y
    return msg


def _heading(stamp, theta):
    msg = Vector3Stamped()
    msg.header.stamp = stamp
    msg.vector.z = theta
    return msg


def _odom(stamp, v, w):
    msg = Odometry()
    msg.header.stamp = stamp
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = v, w
    return msg


def test_controller_node_survives_fuzz_then_servos(make_node):
    node = make_node(ControllerNode, kind='tmpc')
    commands, stamped, _ = _sinks(node, '_cmd_pub', '_stamped_pub', '_prediction_pub')
    callbacks = {PointStamped: node._on_feature, Vector3Stamped: node._on_heading, Odometry: node._on_odom}

    @FUZZ
    @given(st.one_of(st.builds(_feature, stamps, floats, floats), st.builds(_heading, stamps, floats),
                     st.builds(_odom, stamps, floats, floats)))
    def fuzz(msg):
        n = len(commands)
        _feed('controller_node', callbacks[type(msg)], msg)
        for c in commands[n:]:  # finite and within the experiment's |v|, |w| <= 0.2
            assert _finite(c.linear.x, c.angular.z)
            assert abs(c.linear.x) <= 0.2 + 1e-12 and abs(c.angular.z) <= 0.2 + 1e-12

    fuzz()
    o = np.array([0.5, 0.07, -math.pi / 6, 0.0, 0.0])
    node._on_heading(_heading(_good_stamp(), o[2]))
    node._on_odom(_odom(_good_stamp(), 0.0, 0.0))
    node._on_feature(_feature(_good_stamp(), math.nan, 0.0))  # a zero command: the next step starts afresh
    stamped.clear()
    node._on_feature(_feature(_good_stamp(1 / 30), o[0], o[1]))
    assert len(stamped) == 1 and stamped[0].header.stamp == _good_stamp(1 / 30)
    expected = Controller(ControllerConfig.experiment('tmpc')).step(o)
    assert (stamped[0].twist.linear.x, stamped[0].twist.angular.z) == pytest.approx(tuple(expected), abs=1e-9)
    assert np.any(expected != 0.0)
    print(f'\nfuzz controller_node: {TALLY["controller_node"][0]} / {TALLY["controller_node"][1]} survived, '
          f'commands by status {node._servo.counters.by_status}')


# --- sim_robot_node -----------------------------------------------------------------------------------

def _twist(v, w, x=0.0):
    msg = Twist()
    msg.linear.x, msg.linear.y, msg.angular.z = v, x, w
    return msg


def test_sim_robot_node_survives_fuzz_then_follows_commands(make_node):
    node = make_node(SimRobotNode, lockstep=True, width=64, height=48, fx=60.75, fy=60.62, cx=32.5, cy=24.4,
                     plant='ideal')
    sinks = _sinks(node, '_image_pub', '_info_pub', '_imu_pub', '_odom_pub', '_truth_pub', '_true_feature_pub',
                   '_clock_pub')
    images, _, imus, odoms = sinks[:4]
    node._publish_frame()  # frame 0: the sim now waits for the command answering it

    def current(stamp, use_current):
        """`stamp`, or the stamp of the frame the sim waits on."""
        return Time(sec=ns_to_stamp(node._sim_ns)[0], nanosec=ns_to_stamp(node._sim_ns)[1]) if use_current else stamp

    @FUZZ
    @given(st.integers(0, 2), st.builds(_twist, floats, floats, floats), stamps, st.booleans())
    def fuzz(kind, twist, stamp, use_current):
        n_images, n_imus, n_odoms = len(images), len(imus), len(odoms)
        if kind == 0:
            _feed('sim_robot_node', node._on_cmd, twist)
        elif kind == 1:  # matching the current frame's stamp advances the simulation
            _feed('sim_robot_node', node._on_stamped_cmd, TwistStamped(
                header=Header(stamp=current(stamp, use_current)), twist=twist))
        else:
            _feed('sim_robot_node', node._on_feature, _feature(current(stamp, use_current), twist.linear.x, 0.0))
        assert all(_finite(m.angular_velocity.z) for m in imus[n_imus:])
        assert all(_finite(m.twist.twist.linear.x, m.twist.twist.angular.z, m.pose.pose.position.x)
                   for m in odoms[n_odoms:])
        assert all(len(m.data) == m.step * m.height and (m.width, m.height) == (64, 48) for m in images[n_images:])

    fuzz()
    for _ in range(3):
        n = len(odoms)
        node._on_stamped_cmd(TwistStamped(header=Header(stamp=current(None, True)),
                                          twist=_twist(0.1, 0.05)))
        assert len(odoms) == n + 1
    assert (odoms[-1].twist.twist.linear.x, odoms[-1].twist.twist.angular.z) == pytest.approx((0.1, 0.05), abs=1e-9)
    print(f'\nfuzz sim_robot_node: {TALLY["sim_robot_node"][0]} / {TALLY["sim_robot_node"][1]} survived')


def test_lockstep_sim_waiting_for_a_recorder_steps_on_once_the_command_is_recorded(make_node):
    node = make_node(SimRobotNode, lockstep=True, wait_for_recorder=True, width=64, height=48, fx=60.75, fy=60.62,
                     cx=32.5, cy=24.4, plant='ideal')
    odoms = _sinks(node, '_image_pub', '_info_pub', '_imu_pub', '_odom_pub', '_truth_pub', '_true_feature_pub',
                   '_clock_pub')[3]
    node._publish_frame()
    frame = Time(sec=ns_to_stamp(node._sim_ns)[0], nanosec=ns_to_stamp(node._sim_ns)[1])
    node._on_recorded(Header(stamp=Time(sec=0, nanosec=1)))   # an older frame's acknowledgement
    node._on_stamped_cmd(TwistStamped(header=Header(stamp=frame), twist=_twist(0.1, 0.0)))
    assert len(odoms) == 1   # the command is in, the recording of it not yet
    node._on_recorded(Header(stamp=frame))
    assert len(odoms) == 2
    node._on_recorded(Header(stamp=frame))   # a repeated acknowledgement does not step again
    assert len(odoms) == 2
