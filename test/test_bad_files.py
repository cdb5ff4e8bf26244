"""Bad files given to the console scripts: one error line naming the file, non-zero exit, no output left.

Every combination of damaged bag x {gpmpc replay, gpmpc mismatch} and damaged YAML x {gpmpc replay
--params, gpmpc mismatch --sim, each node's --params-file} runs as a subprocess, as a user would.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from gpmpc_ros.commands.loop import config_file
from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, read_cdr, read_messages

BIN = Path(sys.executable).parent
NODES = ('perception_node', 'gyro_node', 'controller_node', 'sim_robot_node')
TIMEOUT_S = 600   # [s] a fresh checkout's first replay also compiles the numba kernels (minutes under load)


@pytest.fixture(scope='module')
def good_bag(tmp_path_factory):
    """A valid ROS 2 MCAP bag of 300 small mono8 images on the camera topic (no tag in them)."""
    path = tmp_path_factory.mktemp('bags') / 'images'
    T = TYPESTORE.types
    rng = np.random.default_rng(0)
    with BagWriter(path) as writer:
        for k in range(300):
            ns = 10**9 + k * 10**7
            header = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9,
                                                                                     nanosec=ns % 10**9),
                                              frame_id='camera')
            writer.write('/camera/color/image_raw', 'sensor_msgs/msg/Image', ns, T['sensor_msgs/msg/Image'](
                header=header, height=32, width=32, encoding='mono8', is_bigendian=0, step=32,
                data=rng.integers(0, 256, 32 * 32, dtype=np.uint8)))
    return path


@pytest.fixture(scope='module')
def chatter_bag(tmp_path_factory):
    """A valid bag with none of the topics either command wants."""
    path = tmp_path_factory.mktemp('bags') / 'chatter'
    with BagWriter(path) as writer:
        writer.write('/chatter', 'std_msgs/msg/String', 10**9, TYPESTORE.types['std_msgs/msg/String'](data='hi'))
    return path


def _bad_bag(kind, good, tmp):
    """A damaged copy of the bag `good` of `kind` in `tmp`; returns its path."""
    mcap = next(good.glob('*.mcap'))
    data = mcap.read_bytes()
    if kind == 'empty':
        (tmp / 'bag.mcap').write_bytes(b'')
        return tmp / 'bag.mcap'
    if kind == 'truncated file':
        (tmp / 'bag.mcap').write_bytes(data[: len(data) // 2])
        return tmp / 'bag.mcap'
    if kind in ('truncated directory', 'zeroed chunk'):
        (tmp / 'bag').mkdir()
        (tmp / 'bag' / 'metadata.yaml').write_bytes((good / 'metadata.yaml').read_bytes())
        cut = len(data) // 2 if kind == 'truncated directory' else len(data) * 3 // 10
        damaged = data[:cut] if kind == 'truncated directory' else data[:cut] + bytes(4000) + data[cut + 4000:]
        (tmp / 'bag' / mcap.name).write_bytes(damaged)
        return tmp / 'bag'
    if kind == 'text':
        (tmp / 'bag.mcap').write_text('not a bag\n')
        return tmp / 'bag.mcap'
    if kind == 'yaml instead of bag':
        return config_file('sim.yaml')
    if kind == 'directory without metadata':
        (tmp / 'bag').mkdir()
        return tmp / 'bag'
    raise AssertionError(kind)


def _bad_yaml(kind, good, tmp):
    """A damaged YAML file of `kind` in `tmp`; returns its path."""
    path = tmp / 'params.yaml'
    text = config_file('sim.yaml').read_text()
    if kind == 'empty':
        path.write_text('')
    elif kind == 'truncated':  # cut inside a flow sequence: unbalanced '['
        path.write_text(text[: text.index('initial_state: [') + len('initial_state: [0.5, 0.')])
    elif kind == 'list':
        path.write_text('- perception_node\n- gyro_node\n')
    elif kind == 'bag instead of yaml':
        path.write_bytes(next(good.glob('*.mcap')).read_bytes())
    else:
        raise AssertionError(kind)
    return path


def _run(argv):
    result = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=TIMEOUT_S)
    return result.returncode, result.stderr.strip().splitlines()


def _assert_one_error_line(rc, err, bad):
    assert rc != 0
    assert len(err) == 1, err
    assert str(bad) in err[0]


def _assert_no_output(out):
    assert not out.exists()
    assert not list(out.parent.glob(f'.{out.name}.*')), 'a staged output directory was left behind'


BAGS = ['empty', 'truncated file', 'truncated directory', 'zeroed chunk', 'text', 'yaml instead of bag',
        'directory without metadata', 'valid bag, wrong topics']
YAMLS = ['empty', 'truncated', 'list', 'bag instead of yaml']


@pytest.mark.parametrize('command', ['replay', 'mismatch'])
@pytest.mark.parametrize('kind', BAGS)
def test_bad_bag(command, kind, good_bag, chatter_bag, tmp_path):
    bad = chatter_bag if kind == 'valid bag, wrong topics' else _bad_bag(kind, good_bag, tmp_path)
    out = tmp_path / 'out' / 'result'
    rc, err = _run([BIN / 'gpmpc', command, bad, '--out', out])
    _assert_one_error_line(rc, err, bad)
    _assert_no_output(out)


@pytest.mark.parametrize('option', ['replay --params', 'mismatch --sim'])
@pytest.mark.parametrize('kind', YAMLS)
def test_bad_yaml_to_command(option, kind, good_bag, tmp_path):
    bad = _bad_yaml(kind, good_bag, tmp_path)
    command, flag = option.split()
    out = tmp_path / 'out' / 'result'
    rc, err = _run([BIN / 'gpmpc', command, good_bag, flag, bad, '--out', out])
    _assert_one_error_line(rc, err, bad)
    _assert_no_output(out)


@pytest.mark.parametrize('node', NODES)
@pytest.mark.parametrize('kind', YAMLS)
def test_bad_params_file_to_node(node, kind, good_bag, tmp_path):
    bad = _bad_yaml(kind, good_bag, tmp_path)
    rc, err = _run([BIN / node, '--ros-args', '--params-file', bad])
    _assert_one_error_line(rc, err, bad)


def _without_crcs(good: Path, path: Path) -> Path:
    """`good` written again by rosbags' own writer, whose chunks carry no CRC (as other tools' bags may not)."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for m in read_cdr(good):
            if m.topic not in connections:
                connections[m.topic] = writer.add_connection(m.topic, m.msgtype, typestore=TYPESTORE)
            writer.write(connections[m.topic], m.timestamp, m.msg)
    return path


@pytest.mark.parametrize('crcs, error', [
    (True, 'damaged or truncated bag: an MCAP chunk fails its CRC check: the file changed after it was written$'),
    (False, r'damaged bag: read \d+ of the 300 messages its index lists$')])
def test_damaged_chunk_is_an_error_not_a_short_read(good_bag, tmp_path, crcs, error):
    """rosbags ends its iteration early at a zeroed chunk, without an error; in a bag the package wrote, the
    chunk's CRC names the damage first (before, that bag carried no CRCs either)."""
    bag = good_bag if crcs else _without_crcs(good_bag, tmp_path / 'plain')
    (tmp_path / 'damaged').mkdir()
    with pytest.raises(BagError, match=error):
        list(read_messages(_bad_bag('zeroed chunk', bag, tmp_path / 'damaged')))


def test_replay_into_existing_directory_leaves_no_partial_bag(good_bag, tmp_path):
    bad = _bad_bag('zeroed chunk', good_bag, tmp_path)  # fails while the replay is writing
    out = tmp_path / 'existing'
    out.mkdir()
    (out / 'notes.txt').write_text('mine\n')
    rc, err = _run([BIN / 'gpmpc', 'replay', bad, '--out', out])
    _assert_one_error_line(rc, err, bad)
    assert sorted(p.name for p in out.iterdir()) == ['notes.txt']


@pytest.mark.parametrize(('node', 'args', 'named'), [
    ('controller_node', ['-p', 'horizon:=0'], ['horizon', 'Min: 1, Max: 200']),
    ('controller_node', ['-p', 'Q:=[1.0,-1.0,0.5,0.0,0.0]'], ['Q', 'non-negative']),
    ('controller_node', ['-p', 'u_min:=[0.3,0.0]'], ['u_min', '< u_max']),
    ('controller_node', ['-p', 'Q:=[1,2,3,4,5]'], ['Q', 'DOUBLE_ARRAY']),
    ('controller_node', ['-p', 'horizn:=20'], ['unknown parameter(s) horizn', 'horizon']),
    ('perception_node', ['-p', 'tag_idd:=3'], ['unknown parameter(s) tag_idd', 'tag_id']),
    ('gyro_node', ['-p', 'bias_durtion:=1.0'], ['unknown parameter(s) bias_durtion', 'bias_duration']),
    ('sim_robot_node', ['-p', 'fps:=30.0'], ['unknown parameter(s) fps', 'frame_rate']),
])
def test_bad_parameter_stops_the_node_at_start_naming_it(node, args, named):
    rc, err = _run([BIN / node, '--ros-args', *args])
    assert rc == 1
    line = next((e for e in err if 'cannot start' in e), None)
    assert line is not None and all(n in line for n in named), err


def test_unknown_key_in_a_nodes_section_is_an_error_but_not_in_the_shared_one(tmp_path):
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters:\n    y_c: 0.2\n'  # shared: gyro_node declares no y_c
                    'gyro_node:\n  ros__parameters:\n    bias_duration: 1.0\n    initial_headng: 0.0\n')
    rc, err = _run([BIN / 'gyro_node', '--ros-args', '--params-file', path])
    assert rc == 1 and any('unknown parameter(s) initial_headng;' in e for e in err), err  # y_c not listed
