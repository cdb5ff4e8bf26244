"""sim_robot_node: a simulated TurtleBot2 with a D435 looking at a tag36h11 marker.

Two clocks (DESIGN.md §5a). Real time: a frame every 1/frame_rate s of wall time, stamped with it, the
plant stepped by the time since the previous frame's stamp (a late frame is warned about).
Lock-step: the node publishes `/clock` and renders frame k+1 only once the command answering frame k
has arrived (`gpmpc/command`, stamped with frame k's stamp) and, with `wait_for_recorder`, the
recorder has acknowledged writing it (`RECORDED_TOPIC`), or `lockstep_timeout` of wall time has
passed (at once when the tag is out of view: no feature, so no command, can answer that frame); so
the closed loop does not depend on the machine's speed, and the other nodes run with `use_sim_time`.
A frame that perception did not answer with a feature (`gpmpc/feature`) within `resend_period` is
sent again: large best-effort images can be lost.

For fault and soak runs: `mute` (settable at run time) stops chosen streams, and `task_period`
moves the robot to the next of `task_starts` every so often (heading kept, so the gyro stays right).
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, Imu
from std_msgs.msg import Header

from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.messages import NS_PER_S, ns_to_stamp, stamp_to_ns
from gpmpc_ros.nodes.common import (COMMAND_QOS, RECORDED_TOPIC, SENSOR_QOS, STATE_PUB_QOS, STATE_QOS, WARN_PERIOD_S,
                                    GpmpcNode, check_choice, float_param, int_param, run, described)
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.render import PAPER_INTRINSICS
from gpmpc_ros.robot.sim import (MAX_COMMAND, SimRobot, check_in_image, check_initial_state, check_tag_views,
                                  real_time_step)

PLANTS = ('experiment', 'table1', 'ideal')
STREAMS = ('camera', 'imu', 'odom')  # what `mute` can silence
START_NS = NS_PER_S  # sim time of frame 0: 1 s, as zero stamps read as "unset"
STARTUP_SETTLE_S = 1.0  # [s wall] lock-step: from all nodes connected to frame 0 (a recorder looks every 0.2 s)
#: At start and at run time: on sim time its real-time frames, timed by its own clock, stopped without a word.
USE_SIM_TIME_FALSE = ('parameter use_sim_time must be false for sim_robot_node (at start, and it cannot be set at '
                      'run time): it is the clock')


class SimRobotNode(GpmpcNode):
    """Subscribes `cmd_vel`; publishes camera image and info, `imu`, `odom`, ground truth (and `/clock`)."""

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('sim_robot_node', **kwargs)
        if self.get_parameter('use_sim_time').value:
            raise ValueError(USE_SIM_TIME_FALSE)
        d = self.declare_parameter
        plant = check_choice('plant', d('plant', 'experiment', described(
            'plant preset of core.plant.PlantConfig', choices=PLANTS)).value, PLANTS)
        o0_values = d('initial_state', [0.5, 0.07, -math.pi / 6, 0.0, 0.0], described(
            'o_0 = [x, y (normalised), theta (rad, |theta| <= 2 pi), v (m/s), w (rad/s); |v|, |w| within the '
            'plant\'s saturation, else 100]; the tag wholly in the image (below 16 px across: a warning)')).value
        y_c = d('y_c', 0.2, float_param('feature (tag centre) height above the optical axis [m]', 0.01, 5.0)).value
        rate = d('frame_rate', 30.0, float_param('camera frame rate [Hz]', 1.0, 120.0)).value
        self._lockstep = d('lockstep', False, described(
            'publish /clock and wait for each command before the next frame')).value
        self._lockstep_timeout = d('lockstep_timeout', 10.0, float_param(
            'lock-step: wall time to wait for a command before stepping anyway [s]', 0.01, 60.0)).value
        self._wait_for_recorder = d('wait_for_recorder', False, described(
            'lock-step: frame 0 also waits for a subscriber of sim/ground_truth (the recorder of gpmpc loop), '
            'so that the recording starts where the run does, and frame k+1 for the recorder\'s acknowledgement '
            'of the command of frame k, so that a recorder that falls behind slows the run instead of losing '
            'messages')).value
        self._resend_period = d('resend_period', 0.1, float_param(
            'lock-step: wall time after which a frame without a feature is sent again [s]', 0.01, 10.0)).value
        self._cmd_timeout_ns = int(NS_PER_S * d('cmd_timeout', 0.6, float_param(
            'commands older than this are replaced by zero, as kobuki_ros does [s]; 0 = never',
            0.0, 10.0)).value)
        tag_size = d('tag_size', 0.16, float_param('side of the tag black square [m]', 0.01, 2.0)).value
        tag_id = d('tag_id', 0, int_param('tag36h11 id rendered', 0, 586)).value
        intrinsics = tuple(d(name, value, float_param(f'camera {name} [px]', 1.0, 5000.0)).value
                           for name, value in PAPER_INTRINSICS.items())
        width = d('width', 640, int_param('image width [px]', 16, 4096)).value
        height = d('height', 480, int_param('image height [px]', 16, 4096)).value
        noise = d('pixel_noise', 2.0, float_param('pixel noise std [grey levels]', 0.0, 50.0)).value
        seed = d('seed', 0, int_param('seed of plant and pixel noise', 0, 2**31 - 1)).value
        self._camera_frame = d('camera_frame', 'camera_color_optical_frame', described('camera frame id')).value
        self._task_period_ns = int(NS_PER_S * d('task_period', 0.0, float_param(
            'move the robot to the next of task_starts this often [s]; 0 = never (settable at run time)',
            0.0, 1e6, read_only=False)).value)
        starts = np.array(d('task_starts', [0.3, 0.08, 0.1, 0.11, -0.3, 0.09, 0.45, 0.12], described(
            'task starts [x0, y0, x1, y1, ...] (normalised image point; heading kept, robot at rest; from each, '
            'at the initial heading, the tag wholly in the image; below 16 px across: a warning)')).value,
            dtype=float)
        self._muted = _parse_mute(d('mute', '', described(
            f'comma-separated streams not published, settable at run time (of: {", ".join(STREAMS)})',
            read_only=False)).value)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        config = PlantConfig.from_dict({**getattr(PlantConfig, plant)().to_dict(), 'y_c': y_c})
        o0 = check_initial_state('initial_state', o0_values, config)
        if starts.size % 2:
            raise ValueError(f'parameter task_starts must be [x, y] pairs, got {starts.tolist()}')
        for name, points in (('initial_state', o0[:2]), ('task_starts', starts)):
            check_in_image(name, points, intrinsics=intrinsics, width=width, height=height)
        self._task_starts = starts.reshape(-1, 2)
        self._tasks = 0
        self._sim = SimRobot(config, o0, tag_size=tag_size, tag_id=tag_id, intrinsics=intrinsics,
                             width=width, height=height, noise_std=noise, seed=seed)
        task_starts = np.column_stack([self._task_starts, np.tile([o0[2], 0.0, 0.0], (len(self._task_starts), 1))])
        for warning in check_tag_views('initial_state', self._sim, o0) + check_tag_views('task_starts', self._sim,
                                                                                         task_starts):
            self.announce(warning, level='warning')
        self._period_ns = int(round(NS_PER_S / rate))
        self._info = CameraInfo(**self._sim.camera_info())
        self._image_pub = self.create_publisher(Image, 'camera/color/image_raw', SENSOR_QOS)
        self._info_pub = self.create_publisher(CameraInfo, 'camera/color/camera_info', SENSOR_QOS)
        self._imu_pub = self.create_publisher(Imu, 'imu', SENSOR_QOS)
        self._odom_pub = self.create_publisher(Odometry, 'odom', STATE_PUB_QOS)
        self._truth_pub = self.create_publisher(Odometry, 'sim/ground_truth', STATE_PUB_QOS)
        self._true_feature_pub = self.create_publisher(PointStamped, 'sim/true_feature', STATE_PUB_QOS)
        self.create_subscription(Twist, 'cmd_vel', self._on_cmd, COMMAND_QOS)
        self._cmd = np.zeros(2)
        self._cmd_ns = 0          # sim time of the latest command
        self._sim_ns = START_NS   # time of the latest frame
        self._task_ns = START_NS  # time the current task began
        self._waiting_since: float | None = None  # lock-step: wall time since frame k went out
        self._sent_at = 0.0                       # lock-step: wall time frame k was last sent
        self._answered = False                    # lock-step: perception's feature of frame k arrived
        self._wait_limit_s = 0.0                  # lock-step: wall time to wait for the command of frame k
        self._connected_at: float | None = None   # lock-step: wall time the other nodes were all connected
        self._image: Image | None = None          # the last frame rendered, for resends
        self._commanded = False                   # lock-step: the command answering frame k arrived
        self._recorded_ns = -1                    # lock-step: stamp of the newest command the recorder wrote
        if self._lockstep:
            self._clock_pub = self.create_publisher(Clock, '/clock', STATE_QOS)
            self.create_subscription(TwistStamped, 'gpmpc/command', self._on_stamped_cmd, COMMAND_QOS)
            self.create_subscription(PointStamped, 'gpmpc/feature', self._on_feature, STATE_QOS)
            if self._wait_for_recorder:
                self.create_subscription(Header, RECORDED_TOPIC, self._on_recorded, STATE_QOS)
            self.create_timer(0.005, self._on_lockstep_timer)
        else:
            self._sim_ns = self._task_ns = self.get_clock().now().nanoseconds
            self.create_timer(self._period_ns / NS_PER_S, self._advance)
        self.announce(f'{plant} plant from o0 = {o0.tolist()}, {rate:g} fps, '
                      f'{"lock-step on /clock" if self._lockstep else "real time"}')

    use_sim_time_description = '[bool] must stay false: the sim publishes /clock (at start, and at run time)'

    def use_sim_time_refusal(self, value: Any) -> str:
        """The sim is the clock: use_sim_time stays false, at start and at run time."""
        return USE_SIM_TIME_FALSE

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        # rclpy runs the callback added last first: refused here before anything of the batch is applied
        refusal = self._refuse_use_sim_time(params)
        if not refusal.successful:
            return refusal
        # all of the request checked before any of it is applied: a refused request changes nothing
        changes = {}
        for param in params:
            if param.name == 'mute':
                try:
                    changes['mute'] = _parse_mute(param.value)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            elif param.name == 'task_period':
                changes['task_period'] = int(NS_PER_S * param.value)
        if 'mute' in changes:
            self._muted = changes['mute']
            self.get_logger().info(f'muted: {sorted(self._muted) or "nothing"}')
        if 'task_period' in changes:
            self._task_period_ns = changes['task_period']
            self.get_logger().info(f'task_period: {self._task_period_ns / NS_PER_S:g} s')
        return SetParametersResult(successful=True)

    def _on_cmd(self, msg: Twist) -> None:
        u = np.array([msg.linear.x, msg.angular.z], dtype=float)
        if not np.all(np.abs(u) <= MAX_COMMAND):  # also NaN
            self.get_logger().warning(f'cmd_vel skipped: {u.tolist()} not finite or beyond ±{MAX_COMMAND:g}',
                                      throttle_duration_sec=WARN_PERIOD_S)
            return
        self._cmd, self._cmd_ns = u, self._sim_ns

    def _on_stamped_cmd(self, msg: TwistStamped) -> None:
        """Lock-step: the command answering the current frame advances the simulation."""
        if self._waiting_since is None or stamp_to_ns(msg.header.stamp) != self._sim_ns or self._commanded:
            return
        self._on_cmd(msg.twist)
        self._commanded = True
        self._advance_if_recorded()

    def _on_recorded(self, msg: Header) -> None:
        self._recorded_ns = max(self._recorded_ns, stamp_to_ns(msg.stamp))
        self._advance_if_recorded()

    def _advance_if_recorded(self) -> None:
        """Lock-step: frame k's command is in and, with wait_for_recorder, on the recorder's disk."""
        if self._waiting_since is not None and self._commanded and (
                not self._wait_for_recorder or self._recorded_ns >= self._sim_ns):
            self._advance()

    def _on_feature(self, msg: PointStamped) -> None:
        if stamp_to_ns(msg.header.stamp) == self._sim_ns:
            self._answered = True

    def _on_lockstep_timer(self) -> None:
        now = time.monotonic()
        if self._waiting_since is None:
            # Frame 0 once perception, gyro and controller are connected, and STARTUP_SETTLE_S later,
            # so that a recorder that subscribes late sees it too (a replay starts where the run did).
            if not self._peers_connected():
                self._connected_at = None
            elif self._connected_at is None:
                self._connected_at = now
            elif now - self._connected_at >= STARTUP_SETTLE_S:
                self._publish_frame()
        elif now - self._waiting_since > self._wait_limit_s:
            if self._wait_limit_s:
                self.get_logger().warning('no command for the last frame' if not self._commanded else
                                          'the recorder has not acknowledged the last frame, stepping on',
                                          throttle_duration_sec=WARN_PERIOD_S)
            self._advance()
        elif not self._answered and now - self._sent_at > self._resend_period:
            self._publish_camera()

    def _peers_connected(self) -> bool:
        """Lock-step: something subscribes image, IMU and odometry (and ground truth, if waiting for a
        recorder), and heading and commands are published."""
        # With a recorder, IMU and odometry have two readers each: a gyro that missed IMU samples the
        # recorder kept estimated another bias than a replay of the recording does.
        readers = 2 if self._wait_for_recorder else 1
        return bool(self._image_pub.get_subscription_count() and self._imu_pub.get_subscription_count() >= readers
                    and self._odom_pub.get_subscription_count() >= readers and self.count_publishers('gpmpc/heading')
                    and self.count_publishers('gpmpc/command')
                    and (self._truth_pub.get_subscription_count() or not self._wait_for_recorder))

    def _advance(self) -> None:
        """Apply the command until the new frame's stamp, then publish the frame.

        Lock-step: one frame period exactly. Real time: the time since the previous frame's stamp
        (`real_time_step`), so that a late frame's stamp, gyro and odometry agree with the motion
        (with a fixed 1/frame_rate step, a 120 fps sim managing 93 fps moved at 77 % of the command).
        """
        if self._lockstep:
            step_ns = self._period_ns
        else:
            now_ns = self.get_clock().now().nanoseconds
            if self._image is None:
                # frame 0, the start as it is, at the first tick: start-up (~0.1 s) is no late frame
                self._sim_ns = self._task_ns = now_ns
                self._publish_frame()
                return
            step_ns, late = real_time_step(now_ns - self._sim_ns, self._period_ns)
            if late is not None:
                self.get_logger().warning(late, throttle_duration_sec=WARN_PERIOD_S)
            if not step_ns:
                return
        stale = self._cmd_timeout_ns and self._sim_ns - self._cmd_ns > self._cmd_timeout_ns
        self._sim.step(np.zeros(2) if stale else self._cmd, step_ns / NS_PER_S)
        self._sim_ns = self._sim_ns + step_ns if self._lockstep else now_ns
        if self._task_period_ns and self._sim_ns - self._task_ns >= self._task_period_ns:
            self._next_task()
        self._publish_frame()

    def _next_task(self) -> None:
        x, y = self._task_starts[self._tasks % len(self._task_starts)]
        self._tasks += 1
        self._sim.restart(np.array([x, y, self._sim.plant.pose[2], 0.0, 0.0]), seed_offset=self._tasks)
        self._cmd, self._task_ns = np.zeros(2), self._sim_ns
        self.get_logger().info(f'task {self._tasks}: robot moved to x = {x:g}, y = {y:g}')

    def _header(self) -> Header:
        header = Header(frame_id=self._camera_frame)
        header.stamp.sec, header.stamp.nanosec = ns_to_stamp(self._sim_ns)
        return header

    def _publish_camera(self, header: Header | None = None) -> None:
        """Render and publish frame `header`; without one, send the last frame again (the same pixels,
        noise included, so a lock-step run does not depend on which copy perception answered)."""
        if header is not None:
            self._info.header = header
            fields = array_to_image(self._sim.image())
            data = fields.pop('data')
            self._image = Image(header=header, **fields)
            self._image.data = data  # after construction: Image(data=...) converts element by element
        if 'camera' in self._muted:
            return
        self._info_pub.publish(self._info)
        self._image_pub.publish(self._image)
        self._sent_at = time.monotonic()

    def _publish_frame(self) -> None:
        header = self._header()
        if self._lockstep:
            self._clock_pub.publish(Clock(clock=header.stamp))
        plant = self._sim.plant
        imu = Imu()
        imu.header.stamp, imu.header.frame_id = header.stamp, 'gyro_link'
        imu.orientation_covariance[0] = -1.0  # no orientation estimate (REP-145)
        imu.angular_velocity.z = plant.imu_rate()
        if 'imu' not in self._muted:
            self._imu_pub.publish(imu)
        v, w = plant.odom_velocity()
        if 'odom' not in self._muted:
            self._odom_pub.publish(_odometry(header, 'odom', plant.pose, v, w))
        self._publish_camera(header)  # after the IMU and odometry of frame k, so they come before its feature
        # Ground truth is for analysis only: after the camera, out of the image-to-command path.
        truth = plant.true_observation()
        self._truth_pub.publish(_odometry(header, 'world', plant.pose, truth[3], truth[4]))
        feature = PointStamped()
        feature.header = header
        feature.point.x, feature.point.y = float(truth[0]), float(truth[1])
        self._true_feature_pub.publish(feature)
        if self._lockstep:
            self._waiting_since = time.monotonic()
            self._answered = self._commanded = False
            # Nothing can answer a frame without the tag: step on at once rather than after
            # lockstep_timeout of wall time, so sim time (and the controller's watchdog, and the next
            # task) go on while the tag is lost.
            self._wait_limit_s = self._lockstep_timeout if self._sim.tag_in_view() else 0.0


def _parse_mute(value: str) -> frozenset[str]:
    """The streams named in a `mute` value such as 'camera,imu'; a ValueError names an unknown one."""
    names = frozenset(n.strip() for n in value.split(',') if n.strip())
    if names - set(STREAMS):
        raise ValueError(f'parameter mute: unknown stream(s) {sorted(names - set(STREAMS))}, expected {list(STREAMS)}')
    return names


def _odometry(header: Header, frame: str, pose: np.ndarray, v: float, w: float) -> Odometry:
    """Planar Odometry of pose [X m, Y m, yaw rad] and body twist [v m/s, w rad/s]."""
    msg = Odometry()
    msg.header.stamp, msg.header.frame_id, msg.child_frame_id = header.stamp, frame, 'base_footprint'
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(pose[0]), float(pose[1])
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = math.sin(pose[2] / 2), math.cos(pose[2] / 2)
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = float(v), float(w)
    return msg


def main(args: list[str] | None = None) -> int:
    """Console script `sim_robot_node`."""
    return run(SimRobotNode, args)
