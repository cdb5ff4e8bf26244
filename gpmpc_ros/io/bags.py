"""Bag reading and writing with rosbags: ROS 2 (MCAP, sqlite3) and ROS 1, no ROS installation needed.

Every failure to open or read a bag - missing, empty, truncated, not a bag - surfaces as one
`BagError` whose message names the file and what is wrong.
"""
from __future__ import annotations

import shutil
import struct
from binascii import crc32
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.convert.converter import migrate_bytes
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from gpmpc_ros.io.messages import ns_to_stamp

#: The message types of ROS 2 Jazzy; recordings are written with these definitions.
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_STORAGE = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}

#: rosbags' words for a file cut short or overwritten (a recording killed or copied incompletely), and
#: what they mean; its own messages name neither the cause nor, for ROS 1, more than a tuple's repr.
_DAMAGE = (('File end magic is invalid', 'the MCAP file has no end record'),
           ('Chunk checksum mismatch', 'an MCAP chunk fails its CRC check: the file changed after it was written'),
           ('Chunk size mismatch', 'an MCAP chunk does not decompress to the size it records'),
           ('Truncated record', 'an MCAP record is cut short'),
           ('Bag index looks damaged', 'the ROS 1 index cannot be read'),
           ('database disk image is malformed', 'the sqlite3 database is malformed'))
#: MCAP's magic bytes, and the opcodes of its Chunk and Data End records (the MCAP specification).
_MCAP_MAGIC = b'\x89MCAP0\r\n'
_MCAP_CHUNK, _MCAP_DATA_END = 0x06, 0x0F


def header_msg(stamp_ns: int, frame_id: str = '') -> Any:
    """A rosbags std_msgs/Header stamped `stamp_ns` [ns]."""
    sec, nanosec = ns_to_stamp(stamp_ns)
    time = TYPESTORE.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)
    return TYPESTORE.types['std_msgs/msg/Header'](stamp=time, frame_id=frame_id)


def twist_msg(v: float, w: float) -> Any:
    """A rosbags geometry_msgs/Twist of forward speed `v` [m/s] and yaw rate `w` [rad/s]."""
    vector = TYPESTORE.types['geometry_msgs/msg/Vector3']
    return TYPESTORE.types['geometry_msgs/msg/Twist'](linear=vector(x=float(v), y=0.0, z=0.0),
                                                      angular=vector(x=0.0, y=0.0, z=float(w)))


class BagError(ValueError):
    """A bag that cannot be opened, read or written; the message names the file."""


@dataclass(frozen=True)
class BagMessage:
    """One recorded message.

    Attributes:
        topic: Topic name.
        msgtype: ROS type name, e.g. ``sensor_msgs/msg/Image``.
        timestamp: Receive time recorded in the bag [ns].
        msg: The message, a rosbags dataclass with the ROS field names (or CDR bytes, see `read_cdr`).
    """

    topic: str
    msgtype: str
    timestamp: int
    msg: Any


def _bag_paths(path: Path) -> list[Path]:
    """AnyReader's argument: a ROS 1 ``.bag`` file, or a ROS 2 directory or single storage file."""
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    if path.is_file() and path.stat().st_size == 0:
        raise BagError(f'{path}: empty file, not a bag')
    if path.is_dir() and not (path / 'metadata.yaml').is_file():
        raise BagError(f'{path}: directory without metadata.yaml, not a ROS 2 bag')
    return [path]


def _read_error(path: Path, exc: Exception) -> BagError:
    """One BagError for whatever rosbags raised: the file first, then the likely cause where it is known."""
    text = str(exc) or type(exc).__name__
    for sign, meaning in _DAMAGE:
        if sign in text:
            return BagError(f'{path}: damaged or truncated bag: {meaning}')
    return BagError(f'{path}: cannot read bag: {text}')


def _iterate(path: str | Path, topics: Iterable[str] | None, *, cdr: bool) -> Iterator[BagMessage]:
    path = Path(path)
    wanted = None if topics is None else set(topics)
    try:
        with AnyReader(_bag_paths(path), default_typestore=TYPESTORE) as reader:
            connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
            if not connections:  # rosbags reads every connection when given none
                return
            cache: dict[str, object] = {}
            expected, count = sum(c.msgcount for c in connections), 0
            for conn, timestamp, raw in reader.messages(connections=connections):
                count += 1
                try:
                    if cdr and reader.is2:
                        data = bytes(raw)
                    elif cdr:  # ROS 1 -> Jazzy CDR, as `rosbags-convert` does it
                        data = bytes(migrate_bytes(reader.typestore, TYPESTORE, conn.msgtype, conn.msgtype,
                                                   cache, raw, src_is2=False, dst_is2=True))
                    else:
                        data = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # overwritten bytes: rosbags' words are about CDR offsets only
                    raise BagError(f'{path}: damaged bag: message {count} of {expected}, on {conn.topic}, does not '
                                   f'decode as {conn.msgtype}: {str(exc) or type(exc).__name__}') from exc
                yield BagMessage(conn.topic, conn.msgtype, timestamp, data)
            if count != expected:  # a damaged chunk ends rosbags' iteration early, without an error
                raise BagError(f'{path}: damaged bag: read {count} of the {expected} messages its index lists')
    except BagError:
        raise
    except Exception as exc:  # rosbags raises many types for damaged files: name the file once
        raise _read_error(path, exc) from exc


def read_messages(path: str | Path, *, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Deserialised messages of a bag in recorded-time order.

    Args:
        path: ROS 2 bag directory, ``.mcap`` / ``.db3`` file, or ROS 1 ``.bag`` file.
        topics: Only these topics (default all).

    Raises:
        BagError: The bag is missing, empty, truncated or not a bag.
    """
    return _iterate(path, topics, cdr=False)


def read_cdr(path: str | Path, *, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Like `read_messages`, but ``msg`` holds the ROS 2 CDR bytes (ROS 1 messages converted)."""
    return _iterate(path, topics, cdr=True)


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its message type and how many messages it holds (over all its connections)."""

    msgtype: str
    count: int


def bag_topics(path: str | Path) -> dict[str, TopicInfo]:
    """Topic name -> type and message count of a bag, from its index (no message is read).

    Raises:
        BagError: The bag cannot be opened.
    """
    path = Path(path)
    try:
        with AnyReader(_bag_paths(path), default_typestore=TYPESTORE) as reader:
            topics: dict[str, TopicInfo] = {}
            for c in reader.connections:
                before = topics.get(c.topic)
                topics[c.topic] = TopicInfo(c.msgtype, c.msgcount + (before.count if before else 0))
            return topics
    except BagError:
        raise
    except Exception as exc:
        raise _read_error(path, exc) from exc


def topic_types(path: str | Path) -> dict[str, str]:
    """Topic name -> message type of a bag.

    Raises:
        BagError: The bag cannot be opened.
    """
    return {topic: info.msgtype for topic, info in bag_topics(path).items()}


def _write_chunk_crcs(mcap: Path) -> None:
    """Fill in the CRC of each uncompressed chunk of the closed MCAP file `mcap`.

    rosbags' MCAP writer leaves every chunk's uncompressed_crc 0, which readers (rosbags' own too)
    take for "not recorded", so a changed byte in a package-written bag was read silently. The
    records are walked as the MCAP specification lays them out: opcode (1 byte), length (uint64),
    content; a Chunk's content starts with message start and end times and uncompressed size
    (3 x uint64), then the CRC (uint32), the compression (uint32-length string) and its records
    (uint64-length bytes).
    """
    with mcap.open('r+b') as f:
        position = len(_MCAP_MAGIC)
        while True:
            f.seek(position)
            head = f.read(9)
            if len(head) < 9 or head[0] == _MCAP_DATA_END:
                return
            length = int.from_bytes(head[1:], 'little')
            if head[0] == _MCAP_CHUNK:
                content = f.read(length)
                compression_length = int.from_bytes(content[28:32], 'little')
                if compression_length == 0:  # BagWriter writes no compressed chunk (its CRC would need decompressing)
                    f.seek(position + 9 + 24)
                    f.write(crc32(content[32 + 8:]).to_bytes(4, 'little'))
            position += 9 + length


class BagWriter:
    """A new ROS 2 bag (Jazzy, format version 9); connections are added on first use of a topic.

    Use as a context manager. If the block raises, the partial bag is deleted so that nothing
    incomplete is left looking like a recording, unless `keep_partial`: then it is closed and kept
    as written (a live recording cut short, e.g. by Ctrl-C, is still a recording of what happened).
    An MCAP bag gets its chunks' CRCs (`_write_chunk_crcs`), so that damage to it is an error on reading.
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap', keep_partial: bool = False) -> None:
        """Args: path: bag directory to create (must not exist); storage: 'mcap' or 'sqlite3';
        keep_partial: keep, closed, what was written when the block raises (default: delete it)."""
        if storage not in _STORAGE:
            raise BagError(f'{path}: unknown storage {storage!r}, expected one of {sorted(_STORAGE)}')
        self.path = Path(path)
        self._writer = Writer(self.path, version=9, storage_plugin=_STORAGE[storage])
        self._connections: dict[str, Any] = {}
        self._keep_partial = keep_partial

    def __enter__(self) -> BagWriter:
        try:
            self._writer.open()
        except Exception as exc:
            raise BagError(f'{self.path}: cannot create bag: {exc}') from exc
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._writer.close()
        if exc_type is not None and not self._keep_partial:
            shutil.rmtree(self.path, ignore_errors=True)
            return
        try:
            for mcap in self.path.glob('*.mcap'):
                _write_chunk_crcs(mcap)
        except OSError as error:
            raise BagError(f'{self.path}: cannot write the chunk CRCs: {error}') from error

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            self._connections[topic] = conn
        elif conn.msgtype != msgtype:
            raise BagError(f'{self.path}: topic {topic} already recorded as {conn.msgtype}, not {msgtype}')
        return conn

    def write_cdr(self, topic: str, msgtype: str, timestamp: int, data: bytes) -> None:
        """Write one CDR-serialised message (as rclpy hands it out with ``raw=True``); timestamp [ns]."""
        self._writer.write(self._connection(topic, msgtype), timestamp, data)

    def write(self, topic: str, msgtype: str, timestamp: int, msg: Any) -> None:
        """Write one rosbags message object (e.g. one read by `read_messages`); timestamp [ns]."""
        self.write_cdr(topic, msgtype, timestamp, bytes(TYPESTORE.serialize_cdr(msg, msgtype)))


def header_stamp(cdr: bytes) -> tuple[int, int]:
    """(sec, nanosec) of a serialised message that starts with a std_msgs/Header.

    The stamp's two 32-bit fields follow the 4-byte CDR encapsulation header, whose second byte says
    the byte order (1: little-endian).
    """
    if len(cdr) < 12:
        raise ValueError(f'header_stamp: {len(cdr)} bytes cannot hold a CDR header and a stamp')
    return struct.unpack_from('<iI' if cdr[1] & 1 else '>iI', cdr, 4)
