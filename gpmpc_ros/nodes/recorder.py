"""An in-process recorder: subscribes to every topic it discovers and writes the CDR bytes to a bag."""
from __future__ import annotations

import importlib
import re
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from gpmpc_ros.io.bags import BagWriter

DISCOVERY_PERIOD_S = 0.2  # [s] how often new topics are looked for


def message_class(msgtype: str) -> Any:
    """The rclpy message class of a type name such as ``sensor_msgs/msg/Image``."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


class Recorder(Node):
    """Records all topics (or those matching `include`, except `exclude`) to `writer`, stamped with the receive time.

    Like `ros2 bag record`, a topic is subscribed reliable when all its publishers are, else best
    effort. Callbacks hand out the raw CDR, so nothing is deserialised on the way to disk.
    """

    def __init__(self, writer: BagWriter, *, include: str = '', exclude: str = '', context: Any = None) -> None:
        """Args: writer: open bag; include: regular expression of the topic names to record ('' = all);
        exclude: of topic names not to record."""
        super().__init__('gpmpc_recorder', context=context)
        self._writer = writer
        self._include = re.compile(include) if include else None
        self._exclude = re.compile(exclude) if exclude else None
        self._topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.latest: dict[str, tuple[int, bytes]] = {}  # topic -> (receive ns, CDR) for progress
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._topics or len(types) != 1 or not self.records(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers or topic.startswith('/rosout') or topic == '/parameter_events':
                continue
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
            qos = QoSProfile(depth=100, durability=DurabilityPolicy.VOLATILE,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)
            msgtype = types[0]
            self._topics[topic] = msgtype
            self.counts[topic] = 0
            self.create_subscription(message_class(msgtype), topic,
                                     lambda raw, t=topic, m=msgtype: self._on_message(t, m, raw), qos, raw=True)

    def records(self, topic: str) -> bool:
        """Whether `topic` is recorded once something publishes it."""
        return ((self._include is None or bool(self._include.search(topic)))
                and not (self._exclude and self._exclude.search(topic)))

    def _on_message(self, topic: str, msgtype: str, raw: bytes) -> None:
        stamp = self.get_clock().now().nanoseconds
        self._writer.write_cdr(topic, msgtype, stamp, raw)
        self.counts[topic] += 1
        self.latest[topic] = (stamp, raw)
