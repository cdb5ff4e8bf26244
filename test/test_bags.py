"""gpmpc_ros.io.bags: round trips, ROS 1 input, and one clear error per damaged file."""
from pathlib import Path

import pytest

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


def test_failed_write_leaves_no_bag(tmp_path):
    with pytest.raises(RuntimeError), BagWriter(tmp_path / 'bag') as writer:
        writer.write('/cmd_vel', TWIST, 0, _twist(0.0, 0.0))
        raise RuntimeError('recorder crashed')
    assert not (tmp_path / 'bag').exists()


@pytest.mark.skipif(not DATA.is_dir(), reason='shared ROS 1 recordings not present')
def test_ros1_bag_reads_and_converts_to_cdr():
    bag = DATA / 'jackal_odom_imu.bag'
    assert topic_types(bag)['/imu/data'] == 'sensor_msgs/msg/Imu'
    first = next(read_cdr(bag, topics=['/imu/data']))
    imu = TYPESTORE.deserialize_cdr(first.msg, 'sensor_msgs/msg/Imu')
    assert imu.header.frame_id == 'base_link'


def _truncated(tmp_path: Path) -> Path:
    source = next(_write(tmp_path / 'whole').glob('*.mcap')).read_bytes()
    path = tmp_path / 'cut.mcap'
    path.write_bytes(source[: len(source) // 2])
    return path


@pytest.mark.parametrize('make, what', [
    (lambda d: d / 'missing.mcap', 'no such file'),
    (lambda d: (d / 'empty.mcap').touch() or d / 'empty.mcap', 'empty file'),
    (lambda d: (d / 'notes.bag').write_text('not a bag') and d / 'notes.bag', 'cannot read bag'),
    (lambda d: d, 'without metadata.yaml'),
    (_truncated, 'cannot read bag'),
])
def test_damaged_bags_raise_one_error_naming_the_file(tmp_path, make, what):
    path = make(tmp_path)
    with pytest.raises(BagError, match=what) as err:
        list(read_messages(path))
    assert str(path) in str(err.value)
