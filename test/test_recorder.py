"""The in-process recorder: what it writes, what it counts as lost, what it acknowledges."""
import pytest
from geometry_msgs.msg import TwistStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from gpmpc_ros.io.bags import TYPESTORE, BagWriter
from gpmpc_ros.io.bags import header_stamp
from gpmpc_ros.nodes.common import RECORDED_TOPIC, STATE_QOS
from gpmpc_ros.nodes.recorder import Recorder
from rclpy_helpers import spin_until


@pytest.fixture
def recording(ros, tmp_path):
    """(executor, probe node, recorder acknowledging /gpmpc/command)."""
    context, executor, probe = ros
    with BagWriter(tmp_path / 'bag') as writer:
        recorder = Recorder(writer, acknowledge='/gpmpc/command', context=context)
        executor.add_node(recorder)
        yield executor, probe, recorder
        executor.remove_node(recorder)   # before the bag closes
        recorder.destroy_node()


def test_a_reader_that_falls_behind_counts_what_it_lost(recording):
    executor, probe, recorder = recording
    publisher = probe.create_publisher(Header, 'chatter', QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    assert spin_until(executor, lambda: recorder.counts.get('/chatter', 0) > 0 or publisher.publish(Header()))
    spin_until(executor, lambda: False, 0.3)   # everything sent so far is in
    received = recorder.counts['/chatter']
    assert recorder.lost['/chatter'] == 0   # those before the subscription matched are not lost: never sent to it
    for _ in range(300):   # without spinning: the recorder's queue (100) keeps only the newest
        publisher.publish(Header())
    assert spin_until(executor, lambda: recorder.counts['/chatter'] - received + recorder.lost['/chatter'] == 300)
    assert recorder.lost['/chatter'] >= 150


def test_each_recorded_command_is_acknowledged_with_its_stamp(recording):
    executor, probe, recorder = recording
    acks = []
    probe.create_subscription(Header, RECORDED_TOPIC, acks.append, STATE_QOS)
    publisher = probe.create_publisher(TwistStamped, '/gpmpc/command', STATE_QOS)
    command = TwistStamped()
    command.header.stamp.sec, command.header.stamp.nanosec = 5, 7
    assert spin_until(executor, lambda: acks or publisher.publish(command))
    assert (acks[0].stamp.sec, acks[0].stamp.nanosec) == (5, 7)
    assert recorder.counts['/gpmpc/command'] >= 1 and RECORDED_TOPIC not in recorder.counts
    spin_until(executor, lambda: False, 0.3)   # the acknowledgements of every command sent so far
    count = len(acks)
    recorder._on_message('/gpmpc/command', 'geometry_msgs/msg/TwistStamped', b'\x00\x01\x00\x00',
                         {'publication_sequence_number': None})   # too short for a stamp: written, not acknowledged
    spin_until(executor, lambda: False, 0.2)
    assert len(acks) == count


@pytest.mark.parametrize('little_endian', [True, False])
def test_header_stamp_reads_either_byte_order(little_endian):
    msg = TYPESTORE.types['geometry_msgs/msg/TwistStamped'](
        header=TYPESTORE.types['std_msgs/msg/Header'](
            stamp=TYPESTORE.types['builtin_interfaces/msg/Time'](sec=-3, nanosec=999_999_999), frame_id='camera'),
        twist=TYPESTORE.types['geometry_msgs/msg/Twist'](
            linear=TYPESTORE.types['geometry_msgs/msg/Vector3'](x=1.0, y=0.0, z=0.0),
            angular=TYPESTORE.types['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.5)))
    cdr = bytes(TYPESTORE.serialize_cdr(msg, 'geometry_msgs/msg/TwistStamped', little_endian=little_endian))
    assert header_stamp(cdr) == (-3, 999_999_999)
    with pytest.raises(ValueError, match='header_stamp'):
        header_stamp(cdr[:8])
