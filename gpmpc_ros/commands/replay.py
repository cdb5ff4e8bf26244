"""`gpmpc replay BAG`: a recording through perception → gyro → controller without DDS, in message-time order.

The same ROS-free pieces the nodes call (perception pipeline, `HeadingIntegrator`, `Servo`) run
on the bag's messages in header-stamp order (IMU and odometry before the image of the same stamp,
as the controller receives them in the lock-step loop), with the stamps as the clock, and with
inline GP refits, so the same bag gives the same commands every time; a lock-step recording made
with inline refits (config/sim.yaml) gives back its own commands. The output bag holds the recorded /gpmpc topics and the
replayed ones under /replay; summary.json compares them. `--publish` instead plays the bag onto
live topics at its recorded pace.
"""
from __future__ import annotations

import argparse
import heapq
import shutil
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gpmpc_ros.commands.loop import config_file, stop_on_sigterm
from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, read_cdr, read_messages, topic_types
from gpmpc_ros.io.config import naming, node_parameters
from gpmpc_ros.io.messages import NS_PER_S, MessageError, header_time, imu_yaw_rate, odom_velocity, stamp_to_ns
from gpmpc_ros.io.output import json_text, output_directory, write_json
from gpmpc_ros.io.report import COMMAND, FEATURE, HEADING, load_run, plot_run, summarise

PREFIX = '/replay'
RECORDED = (FEATURE, HEADING, COMMAND)
#: Look-ahead of the stamp ordering [messages]: a lock-step frame is about ten (inputs and /gpmpc topics).
REORDER_WINDOW = 64
#: Input -> (default topic, the message type it must have).
INPUTS = {'image': ('/camera/color/image_raw', 'sensor_msgs/msg/Image'),
          'info': ('/camera/color/camera_info', 'sensor_msgs/msg/CameraInfo'),
          'imu': ('/imu', 'sensor_msgs/msg/Imu'),
          'odom': ('/odom', 'nav_msgs/msg/Odometry')}
#: Inputs a replay can go without, and what is replayed then: Servo holds a zero command until it has both.
OPTIONAL = {'imu': 'no heading reaches the controller, so every replayed command is zero',
            'odom': 'no odometry reaches the controller, so every replayed command is zero'}
DEFAULT_OUT = 'replay_out'
PUBLISH_PROGRESS_S = 2.0  # [s wall] between progress lines of --publish


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc replay`."""
    parser.add_argument('bag', type=Path, help='ROS 2 bag (MCAP or sqlite3) or ROS 1 .bag')
    parser.add_argument('--out', type=Path, metavar='DIR', help=f'default ./{DEFAULT_OUT}')
    parser.add_argument('--params', type=Path, default=None, metavar='YAML',
                        help='node parameters (default config/sim.yaml)')
    for name, (default, msgtype) in INPUTS.items():
        absent = ('; absent: a warning, and ' + OPTIONAL[name]) if name in OPTIONAL else ''
        parser.add_argument(f'--{name}-topic', metavar='TOPIC',
                            help=f'{msgtype} topic (default {default}{absent}); one named here must be in the bag')
    parser.add_argument('--publish', action='store_true', help='play the bag onto live topics instead')


def input_topics(bag: Path, recorded: dict[str, str], named: dict[str, str | None]) -> tuple[dict[str, str], list[str]]:
    """The topic of each input (`named` by the user, or None for the default), checked against the bag.

    Args:
        recorded: topic -> message type of the bag (`topic_types`).
    Returns: input -> topic, and a warning for each absent default topic of an optional input.
    Raises:
        BagError: a named or required topic is absent, or a topic has the wrong type; the message names
            the bag, the option, the topic and the types.
    """
    topics, warnings = {}, []
    for name, (default, msgtype) in INPUTS.items():
        topic, option = named.get(name) or default, f'--{name}-topic'
        if topic not in recorded:
            if named.get(name) or name not in OPTIONAL:
                raise BagError(f'{bag}: no {topic} ({option}) to replay '
                               f'(topics: {", ".join(sorted(recorded)) or "none"})')
            warnings.append(f'{bag}: no {topic} ({option}): replaying without it, {OPTIONAL[name]}')
        elif recorded[topic] != msgtype:
            raise BagError(f'{bag}: {option} {topic} is {recorded[topic]}, expected {msgtype}')
        topics[name] = topic
    return topics, warnings


def _msg(msgtype: str, **fields: Any) -> Any:
    return TYPESTORE.types[msgtype](**fields)


def _header(stamp_ns: int) -> Any:
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    return _msg('std_msgs/msg/Header', stamp=_msg('builtin_interfaces/msg/Time', sec=sec, nanosec=nanosec),
                frame_id='')


def in_stamp_order(messages: Iterable[Any], *, rank: dict[str, int],
                   window: int = REORDER_WINDOW) -> Iterator[Any]:
    """Bag messages by header stamp, then the `rank` of their topic, then recorded order.

    The recorder receives each topic on its own reader, so the IMU of a frame can land after its
    image; the look-ahead of `window` messages bounds the images held in memory.
    """
    heap: list[tuple[int, int, int, Any]] = []
    for seq, m in enumerate(messages):
        heapq.heappush(heap, (stamp_to_ns(m.msg.header.stamp), rank.get(m.topic, 0), seq, m))
        if len(heap) > window:
            yield heapq.heappop(heap)[-1]
    while heap:
        yield heapq.heappop(heap)[-1]


@dataclass
class ReplayParts:
    """What the three nodes would run, built from one parameters file."""

    detector: Any               # perception.tags finder
    tag_id: int
    gyro: Any                   # nodes.heading.HeadingIntegrator
    servo: Any                  # nodes.servo.Servo
    config: Any                 # core.controller.ControllerConfig (target, tolerance and box to judge by)


def replay_parts(params: Path) -> ReplayParts:
    """Perception, gyro and controller as the nodes build them from `params`.

    Raises:
        ValueError: naming `params`, for a value the parts refuse.
    """
    from gpmpc_ros.core.controller import Controller, node_config
    from gpmpc_ros.nodes.heading import HeadingIntegrator
    from gpmpc_ros.nodes.servo import Servo
    from gpmpc_ros.perception.tags import TagDetector, finder

    p, g, c = (node_parameters(params, n) for n in ('perception_node', 'gyro_node', 'controller_node'))
    with naming(params):
        detector = finder(TagDetector(family=p.get('family', 'tag36h11'), nthreads=1,
                                      quad_decimate=p.get('quad_decimate', 2.0)),
                          tag_id=p.get('tag_id', 0), roi_margin=p.get('roi_margin', 0.5))
        gyro = HeadingIntegrator(initial_heading=g.get('initial_heading', 0.0),
                                 bias_duration_s=g.get('bias_duration', 1.0))
        # The controller parameters the node passes on (absent ones: the preset's, as the node's defaults);
        # inline refits whatever the node used: background refits land at a wall-clock-dependent step.
        config = node_config(c, gp_refit='inline', solve_budget=0.0)   # reproducible: no wall-time cut
        servo = Servo(Controller(config), timeout_s=c.get('timeout', 0.25), deadline_s=0.0,  # deadlines: wall time
                      solve_ahead=c.get('solve_ahead', False))
    return ReplayParts(detector=detector, tag_id=p.get('tag_id', 0), gyro=gyro, servo=servo, config=config)


def replay(bag: Path, out_bag: Path, *, parts: ReplayParts, topics: dict[str, str]) -> dict[str, int]:
    """Run the bag through `parts`; write recorded and replayed /gpmpc topics to `out_bag`."""
    from gpmpc_ros.perception.camera_model import CameraModel
    from gpmpc_ros.perception.image import message_fields
    from gpmpc_ros.perception.pipeline import perceive

    detector, gyro, servo = parts.detector, parts.gyro, parts.servo
    servo.warm_up()  # as the node does
    camera, image_size = None, None
    counts = {'images': 0, 'features': 0, 'commands': 0, 'skipped': 0}
    wanted = set(topics.values()) | set(RECORDED)
    with BagWriter(out_bag) as writer:
        rank = {topics['imu']: 0, topics['odom']: 0, topics['info']: 1, topics['image']: 2}
        for m in in_stamp_order(read_messages(bag, topics=wanted), rank=rank):
            try:
                if m.topic in RECORDED:
                    writer.write(m.topic, m.msgtype, m.timestamp, m.msg)
                    continue
                if m.topic == topics['info']:
                    camera = CameraModel.from_camera_info(k=m.msg.k, d=m.msg.d,
                                                          distortion_model=m.msg.distortion_model)
                    image_size = (m.msg.width, m.msg.height)
                    continue
                now = header_time(m.msg)
                if m.topic == topics['imu']:
                    heading = gyro.update(now, imu_yaw_rate(m.msg))
                    if heading is not None:
                        servo.on_heading(now, heading, stamp_ns=stamp_to_ns(m.msg.header.stamp))
                        writer.write(PREFIX + HEADING, 'geometry_msgs/msg/Vector3Stamped', m.timestamp,
                                     _msg('geometry_msgs/msg/Vector3Stamped', header=m.msg.header,
                                          vector=_msg('geometry_msgs/msg/Vector3', x=0.0, y=0.0, z=heading)))
                elif m.topic == topics['odom']:
                    servo.on_odom(now, *odom_velocity(m.msg), stamp_ns=stamp_to_ns(m.msg.header.stamp))
                elif m.topic == topics['image'] and camera is not None:
                    counts['images'] += 1
                    found = perceive(message_fields(m.msg), detector=detector, camera=camera,
                                     tag_id=parts.tag_id, image_size=image_size)
                    if found is None:
                        continue
                    if not servo.new_frame(stamp_to_ns(m.msg.header.stamp)):
                        counts['skipped'] += 1  # a resent frame: the controller acts on it once
                        continue
                    counts['features'] += 1
                    x, y = (float(v) for v in found.feature)
                    writer.write(PREFIX + FEATURE, 'geometry_msgs/msg/PointStamped', m.timestamp,
                                 _msg('geometry_msgs/msg/PointStamped', header=m.msg.header,
                                      point=_msg('geometry_msgs/msg/Point', x=x, y=y, z=0.0)))
                    command = servo.on_feature(now, x, y)
                    counts['commands'] += 1
                    vec = 'geometry_msgs/msg/Vector3'
                    twist = _msg('geometry_msgs/msg/Twist', linear=_msg(vec, x=float(command.u[0]), y=0.0, z=0.0),
                                 angular=_msg(vec, x=0.0, y=0.0, z=float(command.u[1])))
                    writer.write(PREFIX + COMMAND, 'geometry_msgs/msg/TwistStamped', m.timestamp,
                                 _msg('geometry_msgs/msg/TwistStamped', header=m.msg.header, twist=twist))
                    servo.after_command()  # as the node does once the command is out
            except (MessageError, ValueError):
                counts['skipped'] += 1  # as the nodes do: a bad message is skipped
    return counts


def compare_commands(out_bag: Path) -> dict[str, Any]:
    """Recorded vs replayed commands, matched by the image stamp they answer."""
    recorded, replayed = load_run(out_bag), load_run(out_bag, prefix=PREFIX)
    rec = {round(t, 6): u for t, u in zip(recorded.command_t, recorded.command)}
    pairs = [(rec[round(t, 6)], u) for t, u in zip(replayed.command_t, replayed.command) if round(t, 6) in rec]
    if not pairs:
        return {'matched': 0}
    diff = np.abs(np.array([a - b for a, b in pairs]))
    return {'matched': len(pairs), 'recorded': int(recorded.command.shape[0]),
            'replayed': int(replayed.command.shape[0]),
            'max_abs_diff_v': float(diff[:, 0].max()), 'max_abs_diff_w': float(diff[:, 1].max()),
            'mean_abs_diff_v': float(diff[:, 0].mean()), 'mean_abs_diff_w': float(diff[:, 1].mean())}


def publish(bag: Path) -> int:
    """Play every topic of the bag onto live topics at its recorded timing (like `ros2 bag play`).

    Ctrl-C or SIGTERM (made a KeyboardInterrupt by the caller) ends it between two messages.
    """
    recorded = topic_types(bag)  # a bad bag: one line, before rclpy loads
    _progress(f'playing {bag} onto {len(recorded)} live topic(s): {", ".join(sorted(recorded))}')
    import rclpy
    from rclpy.qos import QoSProfile
    from rclpy.signals import SignalHandlerOptions

    from gpmpc_ros.nodes.recorder import message_class

    # rclpy's own handlers shut the context down under the publish in flight (RCLError on SIGTERM);
    # Python's end the playing between two messages instead.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('gpmpc_replay')
    publishers: dict[str, Any] = {}
    start_wall, start_bag, count = time.monotonic(), None, 0
    last_progress = start_wall
    try:
        for m in read_cdr(bag):
            if m.topic not in publishers:
                publishers[m.topic] = node.create_publisher(message_class(m.msgtype), m.topic, QoSProfile(depth=10))
            start_bag = m.timestamp if start_bag is None else start_bag
            delay = (m.timestamp - start_bag) / NS_PER_S - (time.monotonic() - start_wall)
            if delay > 0:
                time.sleep(delay)
            publishers[m.topic].publish(m.msg)
            count += 1
            if time.monotonic() - last_progress >= PUBLISH_PROGRESS_S:
                last_progress = time.monotonic()
                _progress(f'{(m.timestamp - start_bag) / NS_PER_S:.1f} s of the bag, {count} messages')
    except KeyboardInterrupt:
        _progress('interrupted')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    _progress(f'published {count} messages')
    return 0


def _progress(message: str) -> None:
    print(f'[replay] {message}', file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """`gpmpc replay`."""
    named = {name: getattr(args, f'{name}_topic') for name in INPUTS}
    if args.publish:
        ignored = [f'--{name}-topic' for name, topic in named.items() if topic] + \
            [option for option, value in (('--params', args.params), ('--out', args.out)) if value]
        if ignored:
            raise ValueError(f'--publish plays every topic of the bag as recorded: {", ".join(ignored)} '
                             'does not apply')
        stop_on_sigterm()
        return publish(args.bag)
    params = args.params or config_file('sim.yaml')
    out = args.out or Path(DEFAULT_OUT)
    # Bad parameters, bag, topics or output directory: fail before writing anything.
    parts = replay_parts(params)
    config = parts.config
    topics, warnings = input_topics(args.bag, topic_types(args.bag), named)
    out_bag = out / 'replay_bag'
    if out_bag.exists():
        raise ValueError(f'{out_bag}: exists already; choose another --out')
    created = not out.exists()
    output_directory(out)
    for warning in warnings:
        print(f'gpmpc replay: warning: {warning}', file=sys.stderr, flush=True)
    try:
        counts = replay(args.bag, out_bag, parts=parts, topics=topics)
        box = dict(target=np.asarray(config.o_star), tolerance=np.asarray(config.goal_tolerance),
                   box_min=np.asarray(config.box_min), box_max=np.asarray(config.box_max))
        replayed = load_run(out_bag, prefix=PREFIX)
        summary = {'bag': str(args.bag), 'counts': counts, 'commands': compare_commands(out_bag),
                   'replayed': summarise(replayed, latency=False, **box)}
        plot_run(replayed, out, title='replay', **box)
        write_json(out / 'summary.json', summary)  # last: marks it complete
    except BaseException:
        shutil.rmtree(out if created else out_bag, ignore_errors=True)
        raise
    print(json_text(summary))
    return 0
