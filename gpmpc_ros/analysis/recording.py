"""A recording as plain arrays: commanded velocities, wheel odometry and gyro, each with its own stamps.

`load_recording` reads a bag (ROS 2 MCAP/sqlite3 or ROS 1, through `gpmpc_ros.io.bags`);
`write_recording` writes one as a ROS 2 Jazzy MCAP bag (the concealed-effect test data).
Times are seconds from the first message of any stream; header stamps are used where messages have
them (Odometry, Imu, TwistStamped) and are non-zero, the bag's receive time otherwise. A bag whose
streams are on two clocks (an unstamped Twist on receive time beside sim-time stamps, or beside
sensor stamps later than their own receipt) is an error, not a guess.

Each stream is checked before it is used: a message recorded twice (same stamp and values) is read
once, with a warning, and header stamps that go back more than `MAX_STAMP_BACKSTEP_S` against receive
order (two runs, or a restarted sim clock, in one bag) are an error naming the topic, where and by how
much: merged by stamp, the two runs' samples would interleave into one stream. Smaller back-steps are
put in stamp order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, header_msg, read_messages, topic_types, twist_msg
from gpmpc_ros.io.messages import has_angular_velocity

TWIST_STAMPED = 'geometry_msgs/msg/TwistStamped'
TWIST_TYPES = ('geometry_msgs/msg/Twist', TWIST_STAMPED)
ODOM_TYPE = 'nav_msgs/msg/Odometry'
IMU_TYPE = 'sensor_msgs/msg/Imu'
IMU_AXES = {f'{sign}{axis}' for sign in ('', '-') for axis in 'xyz'}
#: [s] Header stamps further than this (median) from the bag's receive times are on another clock.
MAX_CLOCK_OFFSET_S = 1.0
#: [s] Header stamps this much after their own receive times (90 % of a topic's messages) come from a
#: clock ahead of the recorder's: on one clock a message is received after it is stamped.
MAX_STAMP_LEAD_S = 0.02
#: [s] Header stamps this much before their receive times (median) are a warning: latency, or a clock behind.
MAX_STAMP_LAG_S = 0.1
#: [s] Header stamps this far behind an earlier-received message of their topic start another run
#: (a restarted clock); transport reordering of one topic stays far below it.
MAX_STAMP_BACKSTEP_S = 0.5
#: Share of the odometry speed in twist.linear.y above which the twist is taken to be in the odom frame.
MAX_SIDEWAYS_SHARE = 0.2


@dataclass
class Stream:
    """Samples of one topic: `t` (n,) [s] increasing, `values` (n, k)."""

    t: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Recording:
    """Commanded [v, w] (`cmd`, may be None), odometry [v, w] (`odom`), gyro [w] (`imu`).

    `gyro_axes` holds the IMU-frame rates [x, y, z] at the `imu` stamps (from a bag), for checking
    `imu_axis`; `topics` names the topic each stream was read from; `warnings` are the loader's.
    """

    cmd: Stream | None
    odom: Stream
    imu: Stream
    source: str = ''
    gyro_axes: Stream | None = None
    imu_axis: str = 'z'   # the IMU-frame axis `imu` was read from
    topics: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def duration(self) -> float:
        """Time from the first to the last sample [s]."""
        ends = [s.t[-1] for s in (self.cmd, self.odom, self.imu) if s is not None and len(s)]
        return max(ends) if ends else 0.0


@dataclass
class TopicNames:
    """Topic of each stream (absent: the only topic of the right type in the bag), and the gyro axis."""

    cmd: str | None = '/cmd_vel'
    odom: str | None = '/odom'
    imu: str | None = '/imu'
    imu_axis: str = 'z'   # IMU-frame axis that points up on this robot: x, y, z, -x, -y or -z

    def __post_init__(self) -> None:
        if self.imu_axis not in IMU_AXES:
            raise ValueError(f'imu_axis must be one of {sorted(IMU_AXES)}, got {self.imu_axis!r}')


def _pick(types: dict[str, str], wanted: str | None, accepted: tuple[str, ...], what: str, path: Path,
          *, required: bool, warnings: list[str]) -> str | None:
    """The topic `wanted`, else the only one of an `accepted` type (saying so in `warnings`)."""
    if wanted is not None and wanted in types:
        if types[wanted] not in accepted:
            raise BagError(f'{path}: topic {wanted} is {types[wanted]}, expected {" or ".join(accepted)}')
        return wanted
    candidates = sorted(t for t, ty in types.items() if ty in accepted)
    if len(candidates) == 1:
        warnings.append(f'no {what} topic {wanted}: read {candidates[0]}, the only {types[candidates[0]]} topic')
        return candidates[0]
    if not required:
        return None
    found = f'candidates {candidates}' if candidates else f'no {" or ".join(accepted)} topic'
    raise BagError(f'{path}: no {what} topic {wanted!r} and {found}; name it with --{what}-topic')


def _stamp_ns(msg: object) -> int | None:
    """The header stamp [ns], or None for a message without one (or with a zero stamp)."""
    # Integer nanoseconds: epoch seconds as float64 would lose ~0.2 µs.
    header = getattr(msg, 'header', None)
    if header is not None and (header.stamp.sec or header.stamp.nanosec):
        return header.stamp.sec * 10**9 + header.stamp.nanosec
    return None


def _check_one_clock(path: Path, types: dict[str, str], unstamped: dict[str, int],
                     offsets: dict[str, list[int]], cmd_topic: str | None) -> list[str]:
    """Raise BagError if a stream timed by receive time meets header stamps on another clock; return a
    warning for header stamps well before their receive times (latency, or a clock behind).

    Args:
        unstamped: topic -> messages timed by the bag's receive time.
        offsets: topic -> receive time − header stamp [ns] of its stamped messages.
    """
    on_receive = [topic for topic, n in unstamped.items() if n]
    median = {topic: 1e-9 * float(np.median(d)) for topic, d in offsets.items() if d}
    far = {topic: d for topic, d in median.items() if abs(d) > MAX_CLOCK_OFFSET_S}
    # Received before it was stamped, nearly every message: the stamping clock runs ahead of the recorder's.
    ahead = {topic: median[topic] for topic, d in offsets.items()
             if d and 1e-9 * float(np.percentile(d, 90)) < -MAX_STAMP_LEAD_S and topic not in far}
    behind = {topic: d for topic, d in median.items() if MAX_STAMP_LAG_S < d <= MAX_CLOCK_OFFSET_S}
    if not on_receive:
        return []
    if not far and not ahead:
        return [f'{", ".join(behind)} carry header stamps {max(behind.values()):.3g} s (median) before their '
                f'receive times, while {", ".join(on_receive)} is timed by its receive time: if that is a clock '
                'offset and not latency, a delay fitted across them is the offset; a TwistStamped command topic '
                'avoids it'] if behind else []
    if far:
        message = (f'{path}: {", ".join(on_receive)} has no header stamps (timed by the bag\'s receive time), but '
                   f'{", ".join(far)} carry header stamps {float(np.median(list(far.values()))):.3g} s from their '
                   'receive times: another clock (sim time?), so the streams have no common time axis')
    else:
        message = (f'{path}: {", ".join(on_receive)} has no header stamps (timed by the bag\'s receive time), but '
                   f'{", ".join(ahead)} carry header stamps {-float(np.median(list(ahead.values()))):.3g} s (median) '
                   'after they were received: their clock runs ahead of the recorder\'s, so the streams have no '
                   'common time axis (the offset would be fitted as a delay)')
    if cmd_topic in on_receive:
        stamped = sorted(t for t, ty in types.items() if ty == TWIST_STAMPED)
        message += (f'; name a stamped command topic with --cmd-topic (TwistStamped in this bag: {", ".join(stamped)})'
                    if stamped else '; this bag has no TwistStamped command topic to use instead')
    raise BagError(message)


def _sideways_warning(topic: str, child_frame: str, values: np.ndarray) -> list[str]:
    """A warning when twist.linear.y (column 2 of odometry [v, w, v_y]) carries a large share of the speed,
    worked out on the samples whose values are all finite (the analysis leaves the others out)."""
    finite = values[np.all(np.isfinite(values), axis=1)]
    if not len(finite):
        return []
    speed = float(np.sqrt(np.mean(finite[:, 0] ** 2 + finite[:, 2] ** 2)))
    sideways = float(np.sqrt(np.mean(finite[:, 2] ** 2)))
    if speed == 0.0 or sideways <= MAX_SIDEWAYS_SHARE * speed:
        return []
    return [f'{topic}: twist.linear.y carries {100 * sideways / speed:.0f} % of the speed (RMS {sideways:.3g} of '
            f'{speed:.3g} m/s), but a wheeled robot moves along its x axis: the twist is probably in the odom '
            f'(world) frame, not in child_frame_id {child_frame!r} as REP 105 says, and the forward speed read '
            'from twist.linear.x is wrong wherever the robot does not head along the odom x axis']


def _stream(rows: list[tuple[float, ...]], t0: int) -> tuple[Stream, int]:
    """Rows (stamp [ns], values...) in stamp order with each repeated row (same stamp and values) kept
    once, stamps in seconds from `t0` [ns]; and how many repeats were left out.

    A message recorded twice gave zero second differences, which halved the noise floor and named
    bumps and effects in an effect-free recording.
    """
    ordered = sorted(rows)
    unique = [row for i, row in enumerate(ordered) if i == 0 or row != ordered[i - 1]]
    data = np.array([(1e-9 * (row[0] - t0), *row[1:]) for row in unique], dtype=float).reshape(len(unique), -1)
    return Stream(data[:, 0], data[:, 1:]), len(rows) - len(unique)


def load_recording(path: str | Path, topics: TopicNames | None = None, *, need_cmd: bool = True) -> Recording:
    """Read command, odometry and gyro streams of a bag.

    Args:
        need_cmd: read the command topic; without it (the odometry-yaw-rate reference) `cmd` is None
            and the command topic is not looked at.

    Raises:
        BagError: unreadable bag, missing topic, a stream with fewer than 10 samples, streams on
            different clocks, or header stamps that restart (`MAX_STAMP_BACKSTEP_S`).
    """
    path = Path(path)
    topics = topics or TopicNames()
    types = topic_types(path)
    warnings: list[str] = []
    cmd_topic = (_pick(types, topics.cmd, TWIST_TYPES, 'cmd', path, required=True, warnings=warnings)
                 if need_cmd else None)
    odom_topic = _pick(types, topics.odom, (ODOM_TYPE,), 'odom', path, required=True, warnings=warnings)
    imu_topic = _pick(types, topics.imu, (IMU_TYPE,), 'imu', path, required=True, warnings=warnings)
    child_frame = ''
    read = [t for t in (cmd_topic, odom_topic, imu_topic) if t]
    rows: dict[str, list[tuple[float, ...]]] = {'cmd': [], 'odom': [], 'imu': []}
    unstamped: dict[str, int] = dict.fromkeys(read, 0)
    offsets: dict[str, list[int]] = {topic: [] for topic in read}
    latest: dict[str, int] = {}  # topic -> its latest header stamp so far in receive order [ns]
    first_receive: int | None = None
    no_rate = 0  # IMU messages that say they hold no angular velocity
    for m in read_messages(path, topics=read):
        first_receive = m.timestamp if first_receive is None else first_receive
        if m.topic == imu_topic and not has_angular_velocity(m.msg):
            no_rate += 1  # gyro_node skips these too
            continue
        stamp = _stamp_ns(m.msg)
        if stamp is None:
            unstamped[m.topic] += 1
            t = m.timestamp
        else:
            offsets[m.topic].append(m.timestamp - stamp)
            t = stamp
            back_s = 1e-9 * (latest.get(m.topic, stamp) - stamp)
            if back_s > MAX_STAMP_BACKSTEP_S:
                index, received_s = len(offsets[m.topic]) + unstamped[m.topic], 1e-9 * (m.timestamp - first_receive)
                raise BagError(f'{path}: {m.topic}: header stamps go back {back_s:.3g} s at its message {index}, '
                               f'received {received_s:.2f} s into the bag: two runs or a restarted clock in one bag, '
                               'whose samples merged by stamp would interleave; record one run per bag, or cut this '
                               'one there')
            latest[m.topic] = max(stamp, latest.get(m.topic, stamp))
        if m.topic == cmd_topic:
            twist = m.msg.twist if hasattr(m.msg, 'twist') else m.msg
            rows['cmd'].append((t, twist.linear.x, twist.angular.z))
        elif m.topic == odom_topic:
            twist = m.msg.twist.twist
            child_frame = m.msg.child_frame_id
            rows['odom'].append((t, twist.linear.x, twist.angular.z, twist.linear.y))
        else:
            rates = m.msg.angular_velocity
            rate = getattr(rates, topics.imu_axis[-1])
            rows['imu'].append((t, -rate if topics.imu_axis.startswith('-') else rate, rates.x, rates.y, rates.z))
    read_from = {'cmd': cmd_topic, 'odom': odom_topic, 'imu': imu_topic}
    t0 = min((r[0][0] for r in rows.values() if r), default=0)  # no rows: the length check below raises
    streams: dict[str, Stream] = {}
    for name, topic in read_from.items():
        if topic is None:
            continue
        if len(rows[name]) < 10:
            raise BagError(f'{path}: topic {topic} has {len(rows[name])} messages, need at least 10')
        streams[name], repeats = _stream(rows[name], t0)
        if repeats:
            warnings.append(f'{topic}: {repeats} of its {len(rows[name])} messages repeat an earlier one (same stamp '
                            'and values): each is read once')
    if no_rate:
        warnings.append(f'{imu_topic}: {no_rate} messages with angular_velocity_covariance[0] = -1 (no angular '
                        'velocity) left out')
    warnings += _check_one_clock(path, types, unstamped, offsets, cmd_topic)
    odom, imu = streams['odom'], streams['imu']
    warnings += _sideways_warning(odom_topic, child_frame, odom.values)
    return Recording(cmd=streams.get('cmd'), odom=Stream(odom.t, odom.values[:, :2]),
                     imu=Stream(imu.t, imu.values[:, :1]), source=str(path),
                     gyro_axes=Stream(imu.t, imu.values[:, 1:]), imu_axis=topics.imu_axis,
                     topics={k: v for k, v in read_from.items() if v is not None}, warnings=warnings)


def write_recording(path: str | Path, recording: Recording, topics: TopicNames | None = None,
                    *, start_ns: int = 1_700_000_000 * 10**9) -> None:
    """Write `recording` as a ROS 2 Jazzy MCAP bag (Twist, Odometry, Imu) stamped `start_ns` + t."""
    topics = topics or TopicNames()
    Vector3 = TYPESTORE.types['geometry_msgs/msg/Vector3']
    Odometry = TYPESTORE.types['nav_msgs/msg/Odometry']
    Imu = TYPESTORE.types['sensor_msgs/msg/Imu']
    Pose = TYPESTORE.types['geometry_msgs/msg/Pose']
    PoseCov = TYPESTORE.types['geometry_msgs/msg/PoseWithCovariance']
    TwistCov = TYPESTORE.types['geometry_msgs/msg/TwistWithCovariance']
    Point = TYPESTORE.types['geometry_msgs/msg/Point']
    Quaternion = TYPESTORE.types['geometry_msgs/msg/Quaternion']
    zero_cov = np.zeros(36)
    zero_cov9 = np.zeros(9)

    messages = []
    if recording.cmd is not None:
        messages += [(t, 0, row) for t, row in zip(recording.cmd.t, recording.cmd.values)]
    messages += [(t, 1, row) for t, row in zip(recording.odom.t, recording.odom.values)]
    messages += [(t, 2, row) for t, row in zip(recording.imu.t, recording.imu.values)]
    messages.sort(key=lambda m: (m[0], m[1]))
    identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    with BagWriter(path) as bag:
        for t, kind, row in messages:
            ns = start_ns + int(round(t * 1e9))
            if kind == 0:
                bag.write(topics.cmd, 'geometry_msgs/msg/Twist', ns, twist_msg(*row))
            elif kind == 1:
                odom = Odometry(header=header_msg(ns, 'odom'), child_frame_id='base_link',
                                pose=PoseCov(pose=Pose(position=Point(x=0.0, y=0.0, z=0.0), orientation=identity),
                                             covariance=zero_cov),
                                twist=TwistCov(twist=twist_msg(*row), covariance=zero_cov))
                bag.write(topics.odom, ODOM_TYPE, ns, odom)
            else:
                imu = Imu(header=header_msg(ns, 'imu_link'), orientation=identity, orientation_covariance=zero_cov9,
                          angular_velocity=Vector3(x=0.0, y=0.0, z=float(row[0])),
                          angular_velocity_covariance=zero_cov9,
                          linear_acceleration=Vector3(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=zero_cov9)
                bag.write(topics.imu, IMU_TYPE, ns, imu)
