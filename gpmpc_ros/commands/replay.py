"""`gpmpc replay BAG`: a recording through perception → gyro → controller without DDS, in message-time order.

The same ROS-free pieces the nodes call (perception pipeline, `HeadingIntegrator`, `Servo`) run
on the bag's messages in header-stamp order (IMU and odometry before the image of the same stamp,
as the controller receives them in the lock-step loop), with the stamps as the clock, and with
inline GP refits, so the same bag gives the same commands every time; a lock-step recording made
with inline refits (config/sim.yaml) gives back its own commands. The output bag holds the recorded /gpmpc topics and the
replayed ones under /replay; summary.json compares them. `--publish` instead plays the bag's inputs
onto live topics at its recorded pace.
"""
from __future__ import annotations

import argparse
import heapq
import re
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gpmpc_ros.analysis.run_summary import plot_run, summarise
from gpmpc_ros.cli import stop_on_sigterm
from gpmpc_ros.commands.loop import config_file
from gpmpc_ros.io.bags import (TYPESTORE, BagError, BagMessage, BagWriter, TopicInfo, bag_topics, read_cdr,
                               read_messages, twist_msg)
from gpmpc_ros.io.config import load_params_file, naming, node_parameters, section_applies
from gpmpc_ros.io.messages import NS_PER_S, MessageError, header_time, imu_yaw_rate, odom_velocity, stamp_to_ns
from gpmpc_ros.io.output import json_text, output_directory, write_json
from gpmpc_ros.io.parameters import (GYRO, PERCEPTION, RCLPY, Spec, check_controller, checked, controller_table,
                                     tag_id_spec)
from gpmpc_ros.io.runs import COMMAND, FEATURE, HEADING, load_run
from gpmpc_ros.robot.heading import StillPeriodError

if TYPE_CHECKING:   # imported where used: the controller's kernels load only for a replay
    from gpmpc_ros.core.controller import ControllerConfig
    from gpmpc_ros.perception.tags import TagDetector, TagTracker
    from gpmpc_ros.robot.heading import HeadingIntegrator
    from gpmpc_ros.robot.servo import Servo

PREFIX = '/replay'
RECORDED = (FEATURE, HEADING, COMMAND)
#: Look-ahead of the stamp ordering within one topic [messages]: a resent frame, publishers interleaving;
#: it bounds the images held in memory (16 VGA RGB images: 15 MB).
REORDER_WINDOW = 16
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
#: Velocity commands: `--publish` leaves them out unless asked, and ends each one it played with a zero.
COMMAND_TYPES = ('geometry_msgs/msg/Twist', 'geometry_msgs/msg/TwistStamped')
#: What the package's nodes publish besides commands: played, they would mix with the live nodes' outputs.
NODE_OUTPUTS = re.compile(r'^(/gpmpc/.*|/diagnostics)$')
ACK_TIMEOUT_S = 1.0  # [s wall] for the live subscribers to take a final zero command
#: Why an image was refused, by the start of the error `perceive` raised (perception.pipeline's size check,
#: perception.image's encoding check, tags.tag_feature's camera model); any other error is of its data.
IMAGE_CAUSES = {'image is ': 'size', 'image: encoding': 'encoding', 'camera_info': 'camera_info'}


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc replay`."""
    parser.add_argument('bag', type=Path, help='ROS 2 bag (MCAP or sqlite3) or ROS 1 .bag')
    parser.add_argument('--out', type=Path, metavar='DIR', help=f'default ./{DEFAULT_OUT}')
    parser.add_argument('--params', type=Path, default=None, metavar='YAML',
                        help='node parameters (default config/sim.yaml)')
    parser.add_argument('--gp', type=Path, default=None, metavar='FILE',
                        help='start the controller from this learned GP (a gp_file the node saved; default: an '
                             'empty GP, whatever gp_file the params name)')
    for name, (default, msgtype) in INPUTS.items():
        absent = ('; absent: a warning, and ' + OPTIONAL[name]) if name in OPTIONAL else ''
        parser.add_argument(f'--{name}-topic', metavar='TOPIC',
                            help=f'{msgtype} topic (default {default}{absent}); one named here must be in the bag')
    parser.add_argument('--publish', action='store_true',
                        help='play the bag onto live topics instead: its inputs and /clock, not the velocity '
                             'commands (Twist, TwistStamped), /gpmpc/* or /diagnostics')
    chosen = parser.add_mutually_exclusive_group()
    chosen.add_argument('--topics', nargs='+', metavar='TOPIC', help='with --publish: play only these topics')
    chosen.add_argument('--all-topics', action='store_true',
                        help='with --publish: play every topic, recorded commands included')


def input_topics(bag: Path, recorded: dict[str, TopicInfo],
                 named: dict[str, str | None]) -> tuple[dict[str, str], list[str]]:
    """The topic of each input (`named` by the user, or None for the default), checked against the bag.

    Args:
        recorded: topic -> message type and count of the bag (`bag_topics`).
    Returns: input -> topic, and a warning for each absent or empty default topic of an optional input.
    Raises:
        BagError: a named or required topic is absent or has no messages, or a topic has the wrong type;
            the message names the bag, the option, the topic and the types.
    """
    topics, warnings = {}, []
    for name, (default, msgtype) in INPUTS.items():
        topic, option = named.get(name) or default, f'--{name}-topic'
        required = bool(named.get(name)) or name not in OPTIONAL
        if topic not in recorded:
            if required:
                raise BagError(f'{bag}: no {topic} ({option}) to replay '
                               f'(topics: {", ".join(sorted(recorded)) or "none"})')
            warnings.append(f'{bag}: no {topic} ({option}): replaying without it, {OPTIONAL[name]}')
        elif recorded[topic].msgtype != msgtype:
            raise BagError(f'{bag}: {option} {topic} is {recorded[topic].msgtype}, expected {msgtype}')
        elif recorded[topic].count == 0:
            if required:
                raise BagError(f'{bag}: {option} {topic} has no messages to replay')
            warnings.append(f'{bag}: {topic} ({option}) has no messages: replaying without it, {OPTIONAL[name]}')
        topics[name] = topic
    return topics, warnings


def _msg(msgtype: str, **fields: Any) -> Any:
    return TYPESTORE.types[msgtype](**fields)


def in_stamp_order(streams: Iterable[Iterable[BagMessage]], *, rank: dict[str, int],
                   window: int = REORDER_WINDOW) -> Iterator[BagMessage]:
    """Messages of several streams (one per topic) by header stamp, then the `rank` of their topic, then receive time.

    The recorder receives each topic on its own reader, so one topic can fall behind the others by any
    time (a recorder 1 s behind on the IMU has been seen), but each topic arrives in about publish
    order: so each topic is read on its own and the streams are merged, a look-ahead of `window`
    messages putting one topic's own messages in order (a resent frame).
    """
    def key(m: BagMessage) -> tuple[int, int, int]:
        return stamp_to_ns(m.msg.header.stamp), rank.get(m.topic, 0), m.timestamp

    def ordered(messages: Iterable[BagMessage]) -> Iterator[BagMessage]:
        heap: list[tuple[tuple[int, int, int], int, BagMessage]] = []
        for seq, m in enumerate(messages):
            heapq.heappush(heap, (key(m), seq, m))
            if len(heap) > window:
                yield heapq.heappop(heap)[-1]
        while heap:
            yield heapq.heappop(heap)[-1]

    return heapq.merge(*(ordered(stream) for stream in streams), key=key)


@dataclass
class ReplayParts:
    """What the three nodes would run, built from one parameters file."""

    detector: TagTracker | TagDetector   # perception.tags.finder's
    tag_id: int
    gyro: HeadingIntegrator
    servo: Servo
    config: ControllerConfig    # the target, tolerance and box to judge the replay by
    gp_file: str                # the controller's gp_file ('' = none), which the node loads and replay does not


def _section(sections: Mapping[str, Mapping[str, Any]], node: str, specs: Mapping[str, Spec]) -> dict[str, Any]:
    """What a params file's `sections` set for `node`: its own sections' names all (an undeclared one is refused
    by `checked`, as the node refuses it), the shared sections' ('/**') only those the node declares (rcl drops
    the rest)."""
    own = {name for section, values in sections.items() if section_applies(section, f'/{node}') for name in values}
    return {name: value for name, value in node_parameters(sections, node).items()
            if name in own or name in specs or name in RCLPY}


def replay_parts(params: Path, *, gp: Path | None = None) -> ReplayParts:
    """Perception, gyro and controller as the nodes build them from `params`, its values checked as the nodes
    check theirs (`io.parameters`: names, types, ranges), the absent ones the nodes' defaults.

    The controller starts from the GP saved at `gp` (`Controller.load`), else from an empty one.

    Raises:
        ValueError: naming `params` and the node, for a value the node or the part refuses; naming `gp`
            for a GP the controller cannot load.
    """
    from gpmpc_ros.core.controller import Controller, node_config
    from gpmpc_ros.perception.tags import TagDetector, finder
    from gpmpc_ros.robot.heading import HeadingIntegrator
    from gpmpc_ros.robot.servo import Servo

    sections = load_params_file(params)   # names the file itself
    with naming(f'{params}: perception_node'):
        p = _section(sections, 'perception_node', PERCEPTION)
        # tag_id's range is its family's: checked once the detector is made
        first = checked({k: v for k, v in p.items() if k != 'tag_id'}, PERCEPTION, node='perception_node')
        # one detector thread whatever nthreads: the detections are the same
        detector = TagDetector(family=first['family'], nthreads=1, quad_decimate=first['quad_decimate'])
        p = checked(p, {**PERCEPTION, 'tag_id': tag_id_spec(first['family'], detector.id_count)},
                    node='perception_node')
        detector = finder(detector, tag_id=p['tag_id'], roi_margin=p['roi_margin'])
    with naming(f'{params}: gyro_node'):
        g = checked(_section(sections, 'gyro_node', GYRO), GYRO, node='gyro_node')
        gyro = HeadingIntegrator(initial_heading=g['initial_heading'], bias_duration_s=g['bias_duration'],
                                 max_still_rate=g['max_still_rate'])
    with naming(f'{params}: controller_node'):
        default_table = controller_table()
        c = _section(sections, 'controller_node', default_table)
        preset = checked(c, default_table, node='controller_node')
        c = checked(c, controller_table(preset['scenario'], preset['kind']), node='controller_node')  # its defaults
        check_controller(c)
        # Inline refits whatever the node used: background refits land at a wall-clock-dependent step; no
        # wall-time cut of a solve (budgets), no deadline: reproducible.
        config = node_config(c, gp_refit='inline', solve_budget=0.0, cold_solve_budget=0.0)
    controller = Controller(config) if gp is None else Controller.load(gp, config)   # names the file
    servo = Servo(controller, timeout_s=c['timeout'], deadline_s=0.0, solve_ahead=c['solve_ahead'])
    return ReplayParts(detector=detector, tag_id=p['tag_id'], gyro=gyro, servo=servo, config=config,
                       gp_file=c['gp_file'])


def _image_cause(error: ValueError) -> str:
    """Why an image was refused, from its error: a stamp (`header_time`), or one `IMAGE_CAUSES` names."""
    if isinstance(error, MessageError):
        return 'stamp'
    return next((cause for start, cause in IMAGE_CAUSES.items() if str(error).startswith(start)), 'data')


def replay(bag: Path, out_bag: Path, *, parts: ReplayParts, topics: dict[str, str]) -> dict[str, Any]:
    """Run the bag through `parts`; write recorded and replayed /gpmpc topics to `out_bag`.

    Returns: counts of images, features, commands, skipped messages (resent frames and the `refused`),
        images not perceived for want of an earlier camera_info (`without_camera_info`), `refused`:
        cause ('camera_info', 'image size', 'image encoding', 'image data', 'image stamp', 'image
        camera_info') -> messages refused for it and the first one's reason, and `out_of_order`: topic ->
        messages handed on after a later-stamped one and how far behind the latest stamp the furthest was [s].
    """
    from gpmpc_ros.perception.camera_model import CameraModel, camera_info_fields
    from gpmpc_ros.perception.image import message_fields
    from gpmpc_ros.perception.pipeline import perceive

    detector, gyro, servo = parts.detector, parts.gyro, parts.servo
    servo.warm_up()  # as the node does
    camera, image_size = None, None
    info_refused = None  # why the last camera_info was refused
    counts: dict[str, Any] = {'images': 0, 'features': 0, 'commands': 0, 'skipped': 0, 'without_camera_info': 0,
                              'refused': {}, 'out_of_order': {}}

    def refuse(cause: str, reason: str) -> None:
        """As the nodes do: a bad message is skipped (and warned about)."""
        counts['skipped'] += 1
        counts['refused'].setdefault(cause, {'messages': 0, 'reason': reason})['messages'] += 1

    latest_ns = None  # [ns] the latest header stamp handed on
    with BagWriter(out_bag) as writer:
        for m in read_messages(bag, topics=RECORDED):
            writer.write(m.topic, m.msgtype, m.timestamp, m.msg)
        rank = {topics['imu']: 0, topics['odom']: 0, topics['info']: 1, topics['image']: 2}
        streams = [read_messages(bag, topics=[topic]) for topic in dict.fromkeys(topics.values())]
        for m in in_stamp_order(streams, rank=rank):
            stamp_ns = stamp_to_ns(m.msg.header.stamp)
            if latest_ns is not None and stamp_ns < latest_ns:
                late = counts['out_of_order'].setdefault(m.topic, {'messages': 0, 'max_behind_s': 0.0})
                late['messages'] += 1
                late['max_behind_s'] = max(late['max_behind_s'], (latest_ns - stamp_ns) / NS_PER_S)
            latest_ns = stamp_ns if latest_ns is None else max(latest_ns, stamp_ns)
            if m.topic == topics['info']:
                try:
                    camera = CameraModel.from_camera_info(**camera_info_fields(m.msg))
                except ValueError as exc:   # the last valid one stays in use, as perception_node's
                    info_refused = str(exc)
                    refuse('camera_info', info_refused)
                    continue
                image_size = camera.image_size   # the binned roi: K is in full-resolution pixels
                continue
            image = m.topic == topics['image']
            counts['images'] += image
            try:
                now = header_time(m.msg)
                if m.topic == topics['imu']:
                    heading = gyro.update(now, imu_yaw_rate(m.msg))
                    if heading is not None:
                        servo.on_heading(now, heading, stamp_ns=stamp_ns)
                        writer.write(PREFIX + HEADING, 'geometry_msgs/msg/Vector3Stamped', m.timestamp,
                                     _msg('geometry_msgs/msg/Vector3Stamped', header=m.msg.header,
                                          vector=_msg('geometry_msgs/msg/Vector3', x=0.0, y=0.0, z=heading)))
                elif m.topic == topics['odom']:
                    servo.on_odom(now, *odom_velocity(m.msg), stamp_ns=stamp_ns)
                elif camera is None:
                    if info_refused is None:
                        counts['without_camera_info'] += 1
                    else:
                        refuse('image camera_info', f'no valid camera_info before it, the last refused: {info_refused}')
                else:
                    found = perceive(message_fields(m.msg), detector=detector, camera=camera,
                                     tag_id=parts.tag_id, image_size=image_size)
                    if found is None:
                        continue
                    if not servo.new_frame(stamp_ns):
                        counts['skipped'] += 1  # a resent frame: the controller acts on it once
                        continue
                    counts['features'] += 1
                    x, y = (float(v) for v in found.feature)
                    writer.write(PREFIX + FEATURE, 'geometry_msgs/msg/PointStamped', m.timestamp,
                                 _msg('geometry_msgs/msg/PointStamped', header=m.msg.header,
                                      point=_msg('geometry_msgs/msg/Point', x=x, y=y, z=0.0)))
                    command = servo.finished(servo.on_feature(now, x, y), now)
                    counts['commands'] += 1
                    twist = twist_msg(*command.u)
                    writer.write(PREFIX + COMMAND, 'geometry_msgs/msg/TwistStamped', m.timestamp,
                                 _msg('geometry_msgs/msg/TwistStamped', header=m.msg.header, twist=twist))
                    servo.after_command()  # as the node does once the command is out
            except StillPeriodError as exc:   # the robot moved while the gyro took its bias: no heading yet
                refuse('gyro still period', str(exc))
            except (MessageError, ValueError) as exc:
                if image:
                    refuse(f'image {_image_cause(exc)}', str(exc))
                else:
                    refuse('imu' if m.topic == topics['imu'] else 'odometry', str(exc))
    return counts


def replay_warnings(bag: Path, counts: dict[str, Any], *, topics: dict[str, str]) -> list[str]:
    """What `replay`'s `counts` show went wrong, one warning per cause: images without a camera_info, refused
    camera_info messages and images (each cause with its first reason), messages out of stamp order."""
    warnings = []
    if counts['without_camera_info']:
        warnings.append(f'{bag}: {counts["without_camera_info"]} of the {counts["images"]} images '
                        f'({topics["image"]}) came before any camera_info ({topics["info"]}) and were not perceived')
    for cause, refused in counts['refused'].items():
        n, reason = refused['messages'], refused['reason']
        if cause == 'gyro still period':
            warnings.append(f'{bag}: the gyro\'s still period ({topics["imu"]}) was refused {n} times, no heading '
                            f'(and every command zero) until one passes: {reason}')
        elif cause in ('camera_info', 'imu', 'odometry'):
            topic = topics[{'camera_info': 'info', 'imu': 'imu', 'odometry': 'odom'}[cause]]
            warnings.append(f'{bag}: {n} {cause} messages ({topic}) were refused: {reason}')
        else:
            warnings.append(f'{bag}: {n} of the {counts["images"]} images ({topics["image"]}) were not perceived '
                            f'({cause.removeprefix("image ")}): {reason}')
    for topic, late in counts['out_of_order'].items():
        warnings.append(f'{bag}: {late["messages"]} {topic} messages replayed after later-stamped ones, up to '
                        f'{late["max_behind_s"]:.3f} s behind: the topic is out of stamp order by more than '
                        f'the look-ahead of {REORDER_WINDOW} messages')
    return warnings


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


def publish_topics(bag: Path, recorded: dict[str, TopicInfo], *, only: list[str] | None = None,
                   everything: bool = False) -> tuple[dict[str, str], list[str]]:
    """The topics `--publish` plays (topic -> type) and those it leaves out.

    By default the inputs and /clock (what sim-time nodes run on): recorded velocity commands would
    drive the robot, and the nodes' recorded outputs would mix with the live nodes'.

    Args:
        only: play these topics (`--topics`); everything: play every topic (`--all-topics`).
    Raises:
        BagError: a topic of `only` is not in the bag.
    """
    for topic in only or ():
        if topic not in recorded:
            raise BagError(f'{bag}: no {topic} (--topics) to play (topics: {", ".join(sorted(recorded)) or "none"})')

    def plays(topic: str, msgtype: str) -> bool:
        if only:
            return topic in only
        return everything or not (msgtype in COMMAND_TYPES or NODE_OUTPUTS.match(topic))

    played = {topic: info.msgtype for topic, info in recorded.items() if plays(topic, info.msgtype)}
    return played, sorted(set(recorded) - set(played))


def publish(bag: Path, *, topics: dict[str, str]) -> int:
    """Play `topics` (topic -> type) of the bag onto live topics at its recorded timing (like `ros2 bag play`).

    Ctrl-C or SIGTERM (made a KeyboardInterrupt by the caller) ends it between two messages. Each
    velocity command topic played gets a zero command last, however the playing ends (interrupted, or an
    error of the bag, which is raised after it), so that the robot is not left moving.
    """
    import rclpy
    from rclpy.qos import QoSProfile
    from rclpy.signals import SignalHandlerOptions

    from gpmpc_ros.nodes.recorder import message_class

    # rclpy's own handlers shut the context down under the publish in flight (RCLError on SIGTERM);
    # Python's end the playing between two messages instead.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('gpmpc_replay')
    publishers = {topic: node.create_publisher(message_class(msgtype), topic, QoSProfile(depth=10))
                  for topic, msgtype in topics.items()}
    start_wall, start_bag, count = time.monotonic(), None, 0
    last_progress = start_wall
    try:
        for m in read_cdr(bag, topics=topics):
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
    finally:   # whatever ended the playing: a damaged bag's error too
        try:
            _stop(node, publishers, topics)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
    _progress(f'published {count} messages')
    return 0


def _stop(node: Any, publishers: dict[str, Any], topics: dict[str, str]) -> None:
    """A zero command on each velocity command topic of `topics` (topic -> type) that `publish` played."""
    from rclpy.duration import Duration

    from gpmpc_ros.nodes.recorder import message_class

    stopped = [topic for topic, msgtype in topics.items() if msgtype in COMMAND_TYPES]
    for topic in stopped:
        zero = message_class(topics[topic])()
        if hasattr(zero, 'header'):
            zero.header.stamp = node.get_clock().now().to_msg()
        publishers[topic].publish(zero)
    unacked = [topic for topic in stopped
               if not publishers[topic].wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))]
    if stopped:
        _progress(f'sent a zero command on {", ".join(stopped)}')
    if unacked:
        _progress(f'warning: not every subscriber acknowledged the zero command within '
                  f'{ACK_TIMEOUT_S:g} s on {", ".join(unacked)}: check that the robot has stopped')


def _progress(message: str) -> None:
    print(f'[replay] {message}', file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """`gpmpc replay`; SIGTERM (a CI job's timeout) ends it as Ctrl-C does, leaving no partial output."""
    stop_on_sigterm()
    named = {name: getattr(args, f'{name}_topic') for name in INPUTS}
    for name, topic in named.items():
        if topic is not None and not topic.strip():   # before, the default topic was replayed without a word
            raise ValueError(f'--{name}-topic: must be a topic name, got {topic!r}')
    if args.publish:
        ignored = [f'--{name}-topic' for name, topic in named.items() if topic] + \
            [option for option, value in (('--params', args.params), ('--out', args.out), ('--gp', args.gp))
             if value]
        if ignored:
            raise ValueError(f'--publish plays the bag as recorded: {", ".join(ignored)} does not apply')
        played, left_out = publish_topics(args.bag, bag_topics(args.bag), only=args.topics,  # a bad bag: one
                                          everything=args.all_topics)                       # line, before rclpy
        _progress(f'playing {args.bag} onto {len(played)} live topic(s): {", ".join(sorted(played)) or "none"}')
        if '/clock' in played:
            _progress('/clock is played: nodes with use_sim_time run on the bag\'s time')
        if left_out:
            _progress(f'left out (--topics or --all-topics play them): {", ".join(left_out)}')
        return publish(args.bag, topics=played)
    chosen = [option for option, value in (('--topics', args.topics), ('--all-topics', args.all_topics)) if value]
    if chosen:
        raise ValueError(f'{", ".join(chosen)} applies only with --publish')
    params = args.params or config_file('sim.yaml')
    out = args.out or Path(DEFAULT_OUT)
    # Bad parameters, bag, topics or output directory: fail before writing anything.
    parts = replay_parts(params, gp=args.gp)
    config = parts.config
    if parts.gp_file and args.gp is None:
        print(f'gpmpc replay: warning: {params} names gp_file {parts.gp_file}, which the node loads at start; the '
              'replay starts from an empty GP (--gp FILE starts it from a saved one)', file=sys.stderr, flush=True)
    topics, warnings = input_topics(args.bag, bag_topics(args.bag), named)
    out_bag = out / 'replay_bag'
    if out_bag.exists():
        raise ValueError(f'{out_bag}: exists already; choose another --out')
    created = not out.exists()
    try:
        output_directory(out)
        for warning in warnings:
            print(f'gpmpc replay: warning: {warning}', file=sys.stderr, flush=True)
        counts = replay(args.bag, out_bag, parts=parts, topics=topics)
        for warning in replay_warnings(args.bag, counts, topics=topics):
            print(f'gpmpc replay: warning: {warning}', file=sys.stderr, flush=True)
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
