"""An in-process recorder: subscribes to every topic it discovers and writes the CDR bytes to a bag."""
from __future__ import annotations

import importlib
import re
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from gpmpc_ros.io.bags import BagWriter, header_stamp
from gpmpc_ros.nodes.common import RECORDED_TOPIC, STATE_PUB_QOS, WARN_PERIOD_S

DISCOVERY_PERIOD_S = 0.2  # [s] how often new topics are looked for


def message_class(msgtype: str) -> Any:
    """The rclpy message class of a type name such as ``sensor_msgs/msg/Image``."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


class Recorder(Node):
    """Records all topics (or those matching `include`, except `exclude`) to `writer`, stamped with the receive time.

    Like `ros2 bag record`, a topic is subscribed reliable when all its publishers are, else best
    effort. Callbacks hand out the raw CDR, so nothing is deserialised on the way to disk.

    `lost` counts, per topic with one publisher, the messages that never reached the bag: gaps in
    the publisher's sequence numbers after the first one received (a reader that fell more than its
    queue behind, a best-effort sample dropped on the way).
    """

    def __init__(self, writer: BagWriter, *, include: str = '', exclude: str = '', acknowledge: str = '',
                 context: Any = None) -> None:
        """Args:
            writer: the open bag.
            include: regular expression of the topic names to record ('' = all).
            exclude: regular expression of the topic names not to record.
            acknowledge: a topic of stamped messages whose every recorded message is acknowledged on
                `RECORDED_TOPIC` (a Header with its stamp), so that a lock-step sim can wait for the recorder
                as it waits for the controller ('' = none).
            context: the rclpy context (None: the default).
        """
        super().__init__('gpmpc_recorder', context=context)
        self._writer = writer
        self._include = re.compile(include) if include else None
        self._exclude = re.compile(exclude) if exclude else None
        self._acknowledge = acknowledge
        self._ack_pub = self.create_publisher(Header, RECORDED_TOPIC, STATE_PUB_QOS) if acknowledge else None
        self._topics: dict[str, str] = {}
        self._single_publisher: set[str] = set()
        self._sequence: dict[str, int] = {}  # topic -> the last publication sequence number received
        self.counts: dict[str, int] = {}
        self.lost: dict[str, int] = {}
        self.latest: dict[str, tuple[int, bytes]] = {}  # topic -> (receive ns, CDR) for progress
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._topics or len(types) != 1 or not self.records(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if (not publishers or topic.startswith('/rosout') or topic == '/parameter_events'
                    or topic == RECORDED_TOPIC):
                continue
            if len(publishers) == 1:   # sequence numbers carry no publisher id: gaps mean loss only for one
                self._single_publisher.add(topic)
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
            qos = QoSProfile(depth=100, durability=DurabilityPolicy.VOLATILE,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)
            msgtype = types[0]
            self._topics[topic] = msgtype
            self.counts[topic] = 0
            self.lost[topic] = 0
            self.create_subscription(message_class(msgtype), topic,
                                     lambda raw, info, t=topic, m=msgtype: self._on_message(t, m, raw, info),
                                     qos, raw=True)

    def records(self, topic: str) -> bool:
        """Whether `topic` is recorded once something publishes it."""
        return ((self._include is None or bool(self._include.search(topic)))
                and not (self._exclude and self._exclude.search(topic)))

    def _on_message(self, topic: str, msgtype: str, raw: bytes, info: dict) -> None:
        stamp = self.get_clock().now().nanoseconds
        self._writer.write_cdr(topic, msgtype, stamp, raw)
        self.counts[topic] += 1
        self.latest[topic] = (stamp, raw)
        sequence = info.get('publication_sequence_number')
        if sequence:
            last = self._sequence.get(topic)
            if last is not None and sequence > last + 1 and topic in self._single_publisher:
                self.lost[topic] += sequence - last - 1
            self._sequence[topic] = sequence   # a lower one: the publisher restarted
        if topic == self._acknowledge:
            try:
                sec, nanosec = header_stamp(raw)
            except ValueError as exc:   # written, but not acknowledged: the sim steps on at its timeout
                self.get_logger().warning(f'{topic}: {exc}', throttle_duration_sec=WARN_PERIOD_S)
                return
            ack = Header()
            ack.stamp.sec, ack.stamp.nanosec = sec, nanosec
            self._ack_pub.publish(ack)

