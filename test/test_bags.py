"""gpmpc_ros.io.bags: round trips, ROS 1 input, and one clear error per damaged file."""
import re
from pathlib import Path

import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_typestore

from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, read_cdr, read_messages, topic_types

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'real_robots'
TWIST = 'geometry_msgs/msg/Twist'


def _twist(v: float, w: float):
    vec = TYPESTORE.types['geometry_msgs/msg/Vector3']
    return TYPESTORE.types[TWIST](linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w))


def _write(path: Path, storage: str = 'mcap', n: int = 5) -> Path:
    with BagWriter(path, storage=storage) as writer:
        for i in range(n):
            writer.write('/cmd_vel', TWIST, 1_000 * i, _twist(0.1 * i, -0.05 * i))
    return path


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip(tmp_path, storage):
    bag = _write(tmp_path / 'bag', storage)
    got = list(read_messages(bag))
    assert topic_types(bag) == {'/cmd_vel': TWIST}
    assert [m.timestamp for m in got] == [0, 1_000, 2_000, 3_000, 4_000]
    assert [m.msg.linear.x for m in got] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert [m.msg.angular.z for m in got] == pytest.approx([0.0, -0.05, -0.1, -0.15, -0.2])


def test_cdr_round_trip_and_topic_filter(tmp_path):
    bag = tmp_path / 'bag'
    with BagWriter(bag) as writer:
        writer.write('/a', TWIST, 1, _twist(1.0, 0.0))
        raw = bytes(TYPESTORE.serialize_cdr(_twist(2.0, 0.5), TWIST))
        writer.write_cdr('/b', TWIST, 2, raw)
    (only_b,) = list(read_cdr(bag, topics=['/b']))
    assert only_b.msg == raw


@pytest.mark.parametrize('keep_partial', [False, True])
def test_a_failed_write_leaves_no_bag_unless_asked_to_keep_what_was_written(tmp_path, keep_partial):
    """Kept: closed, with its chunk CRCs, and read back whole (a live recording cut short by Ctrl-C)."""
    with pytest.raises(KeyboardInterrupt), BagWriter(tmp_path / 'bag', keep_partial=keep_partial) as writer:
        writer.write('/cmd_vel', TWIST, 0, _twist(0.0, 0.0))
        writer.write('/cmd_vel', TWIST, 1, _twist(0.5, 0.0))
        raise KeyboardInterrupt
    if keep_partial:
        assert [m.msg.linear.x for m in read_messages(tmp_path / 'bag')] == [0.0, 0.5]
    else:
        assert not (tmp_path / 'bag').exists()


@pytest.mark.skipif(not DATA.is_dir(), reason='shared ROS 1 recordings not present')
def test_ros1_bag_reads_and_converts_to_cdr():
    bag = DATA / 'jackal_odom_imu.bag'
    assert topic_types(bag)['/imu/data'] == 'sensor_msgs/msg/Imu'
    first = next(read_cdr(bag, topics=['/imu/data']))
    imu = TYPESTORE.deserialize_cdr(first.msg, 'sensor_msgs/msg/Imu')
    assert imu.header.frame_id == 'base_link'


def _cut(source: Path, path: Path) -> Path:
    """`path` holding the first half of the file `source`, as a recording killed or copied incompletely."""
    data = source.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _truncated(tmp_path: Path) -> Path:
    return _cut(next(_write(tmp_path / 'whole').glob('*.mcap')), tmp_path / 'cut.mcap')


def _truncated_sqlite3(tmp_path: Path) -> Path:
    return _cut(next(_write(tmp_path / 'whole', 'sqlite3', n=3000).glob('*.db3')), tmp_path / 'cut.db3')


def _truncated_ros1(tmp_path: Path) -> Path:
    noetic = get_typestore(Stores.ROS1_NOETIC)
    whole = tmp_path / 'whole.bag'
    with Ros1Writer(whole) as writer:
        conn = writer.add_connection('/cmd_vel', TWIST, typestore=noetic)
        for i in range(50):
            twist = noetic.types[TWIST](linear=noetic.types['geometry_msgs/msg/Vector3'](x=0.1 * i, y=0.0, z=0.0),
                                        angular=noetic.types['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0))
            writer.write(conn, 10**9 + 1_000 * i, noetic.serialize_ros1(twist, TWIST))
    assert len(list(read_messages(whole))) == 50
    return _cut(whole, tmp_path / 'cut.bag')


@pytest.mark.parametrize('make, what', [
    (lambda d: d / 'missing.mcap', 'no such file'),
    (lambda d: (d / 'empty.mcap').touch() or d / 'empty.mcap', 'empty file'),
    (lambda d: (d / 'notes.bag').write_text('not a bag') and d / 'notes.bag', 'cannot read bag'),
    (lambda d: d, 'without metadata.yaml'),
    (_truncated, 'damaged or truncated bag: the MCAP file has no end record'),
    (_truncated_sqlite3, 'damaged or truncated bag: the sqlite3 database is malformed'),
    (_truncated_ros1, 'damaged or truncated bag: the ROS 1 index cannot be read$'),
])
@pytest.mark.parametrize('read', [lambda p: list(read_messages(p)), topic_types], ids=['read_messages', 'topic_types'])
def test_damaged_bags_raise_one_error_naming_the_file(tmp_path, make, what, read):
    path = make(tmp_path)
    with pytest.raises(BagError, match=what) as err:
        read(path)
    assert str(err.value).startswith(f'{path}: ')
    assert '(' not in str(err.value)  # no tuple repr of rosbags' inner error


@pytest.mark.parametrize('k', [1, 100, 199])  # the message whose bytes change: first, middle, last chunk bytes
def test_a_changed_byte_in_a_package_written_bag_is_an_error(tmp_path, k):
    """rosbags' MCAP writer leaves each chunk's CRC 0 ("not recorded"): before, a flipped bit in a recorded
    velocity was read back silently as another velocity."""
    bag = _write(tmp_path / 'bag', n=200)
    assert [m.msg.linear.x for m in read_messages(bag)] == pytest.approx([0.1 * i for i in range(200)])
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    at = data.find(bytes(TYPESTORE.serialize_cdr(_twist(0.1 * k, -0.05 * k), TWIST)))
    assert at > 0
    data[at + 4] ^= 0x01  # the lowest bit of linear.x's mantissa, after the 4-byte CDR header
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError) as err:
        list(read_messages(bag))
    assert str(err.value) == f'{bag}: damaged or truncated bag: an MCAP chunk fails its CRC check: the file changed ' \
                             'after it was written'


@pytest.mark.parametrize('msgtype, cdr, what', [
    ('std_msgs/msg/String', b'\x00\x01\x00\x00' + bytes(4), 'Invalid string length 0'),
    ('std_msgs/msg/String', b'\x00\x01\x00\x00\x03\x00\x00\x00abc', 'Missing string terminator'),
    ('std_msgs/msg/Float64MultiArray', b'\x00\x01\x00\x00' + b'\xff' * 8, 'Invalid sequence length'),
    (TWIST, b'\x00\x01\x00\x00' + bytes(10), 'buffer'),
])
def test_a_message_that_does_not_decode_is_a_damaged_bag_naming_the_file(tmp_path, msgtype, cdr, what):
    """Bytes overwritten inside a message (in a bag without chunk CRCs): before, "cannot read bag: Invalid
    string length 0 at offset 8.", which does not say the bag is damaged."""
    bag = tmp_path / 'bag'
    with BagWriter(bag) as writer:
        writer.write('/cmd_vel', TWIST, 1, _twist(0.1, 0.0))
        writer.write_cdr('/x', msgtype, 2, cdr)
    with pytest.raises(BagError, match=rf'^{re.escape(str(bag))}: damaged bag: message 2 of 2, on /x, does not decode '
                                       rf'as {msgtype}: .*{what}') as err:
        list(read_messages(bag))
    assert '\n' not in str(err.value)
