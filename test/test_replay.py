"""gpmpc replay: a bag of rendered frames, IMU and odometry gives the same commands twice, in stamp order
whatever the receive order; its topics and options are checked before any output; --publish plays the inputs."""
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from gpmpc_ros.commands.loop import config_file
from gpmpc_ros.commands.replay import PREFIX, replay, replay_parts
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, TopicInfo
from gpmpc_ros.io.runs import load_run
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.render import PAPER_INTRINSICS
from gpmpc_ros.robot.sim import SimRobot

TOPICS = {'image': '/camera/color/image_raw', 'info': '/camera/color/camera_info', 'imu': '/imu', 'odom': '/odom'}
T = TYPESTORE.types


def _header(ns):
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id='camera')


STILL_FRAMES = 16   # frames at rest at the start: the gyro's still period and one frame


def _write_bag(path, frames=45, *, still_frames=STILL_FRAMES, disorder=False, info_size=None, imu_late_ns=0, info_from=0, restart=None,
               odom=False, edit_image=None, edit_info=None):
    """A bag as the sim would record it, with the robot creeping forward and turning.

    disorder: frame 10's image recorded twice (a lock-step resend), frame 20's IMU recorded after its image.
    info_size: (width, height) the camera_info claims, if not the images'.
    imu_late_ns: every IMU sample received that much later (a recorder behind on one topic) [ns].
    info_from: the first frame with a camera_info.
    restart: from this frame on, the stamps start again from frame 0's (a second run in the same bag).
    odom: with odometry (without, every replayed command is zero).
    edit_image, edit_info: fields of an Image, a CameraInfo -> the fields to record instead.
    """
    sim = SimRobot(PlantConfig.experiment(), np.array([0.5, 0.07, -math.pi / 6, 0, 0]), tag_size=0.16, tag_id=0,
                   intrinsics=tuple(PAPER_INTRINSICS.values()))
    info = sim.camera_info()
    if info_size is not None:
        info['width'], info['height'] = info_size
    with BagWriter(path) as writer:
        for k in range(frames):
            ns = 10**9 + k * 10**9 // 30  # received
            h = _header(ns if restart is None or k < restart else ns - restart * 10**9 // 30)
            vec = T['geometry_msgs/msg/Vector3']
            imu = T['sensor_msgs/msg/Imu'](
                header=h, orientation=T['geometry_msgs/msg/Quaternion'](x=0., y=0., z=0., w=1.),
                orientation_covariance=np.zeros(9), angular_velocity=vec(x=0., y=0., z=sim.plant.imu_rate()),
                angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=0., y=0., z=0.),
                linear_acceleration_covariance=np.zeros(9))
            writer.write(TOPICS['imu'], 'sensor_msgs/msg/Imu', ns + imu_late_ns + (3 if disorder and k == 20 else 0),
                         imu)
            if odom:
                v, w = (float(x) for x in sim.plant.odom_velocity())
                writer.write(TOPICS['odom'], 'nav_msgs/msg/Odometry', ns, T['nav_msgs/msg/Odometry'](
                    header=h, child_frame_id='base_footprint', pose=T['geometry_msgs/msg/PoseWithCovariance'](
                        pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=0., y=0., z=0.),
                                                         orientation=T['geometry_msgs/msg/Quaternion'](
                                                             x=0., y=0., z=0., w=1.)),
                        covariance=np.zeros(36)),
                    twist=T['geometry_msgs/msg/TwistWithCovariance'](
                        twist=T['geometry_msgs/msg/Twist'](linear=vec(x=v, y=0., z=0.), angular=vec(x=0., y=0., z=w)),
                        covariance=np.zeros(36))))
            fields = array_to_image(sim.image())
            fields['data'] = np.frombuffer(fields['data'], dtype=np.uint8)
            if k >= info_from:
                info_fields = dict(
                    header=h, height=info['height'], width=info['width'], distortion_model=info['distortion_model'],
                    d=np.array(info['d']), k=np.array(info['k']), r=np.array(info['r']), p=np.array(info['p']),
                    binning_x=0, binning_y=0, roi=T['sensor_msgs/msg/RegionOfInterest'](
                        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                writer.write(TOPICS['info'], 'sensor_msgs/msg/CameraInfo', ns + 1, T['sensor_msgs/msg/CameraInfo'](
                    **(edit_info or dict)(info_fields)))
            image = T['sensor_msgs/msg/Image'](**(edit_image or dict)(dict(header=h, **fields)))
            writer.write(TOPICS['image'], 'sensor_msgs/msg/Image', ns + 2, image)
            if disorder and k == 10:
                writer.write(TOPICS['image'], 'sensor_msgs/msg/Image', ns + 4, image)
            # still for the gyro's bias period (sim.yaml's 0.5 s), as a robot waiting for its heading is
            sim.step(np.array([0.1, 0.1]) if k >= still_frames else np.zeros(2), 1 / 30)
    return path


@pytest.mark.parametrize('solve_ahead', [False, True])
def test_replay_twice_gives_identical_commands(tmp_path, solve_ahead):
    bag = _write_bag(tmp_path / 'in')
    values = yaml.safe_load(config_file('sim.yaml').read_text())
    values['controller_node']['ros__parameters']['solve_ahead'] = solve_ahead
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump(values))
    runs = []
    for i in range(2):
        counts = replay(bag, tmp_path / f'out{i}', parts=replay_parts(params), topics=TOPICS)
        assert counts['features'] == counts['images'] == 45
        runs.append(load_run(tmp_path / f'out{i}', prefix=PREFIX))
    assert runs[0].command.shape == (45, 2)
    np.testing.assert_array_equal(runs[0].command, runs[1].command)
    np.testing.assert_array_equal(runs[0].feature, runs[1].feature)


def test_replay_starts_from_a_saved_gp_when_told(tmp_path, capsys):
    """Before, replay always started from an empty GP: a run whose node had loaded its gp_file replayed
    another controller, without a word."""
    from gpmpc_ros.cli import main
    from gpmpc_ros.core.controller import Controller, node_config

    bag = _write_bag(tmp_path / 'in')
    values = yaml.safe_load(config_file('sim.yaml').read_text())
    saved = Controller(node_config(values['controller_node']['ros__parameters']))
    o = np.asarray(saved.config.o_star) + np.array([0.05, 0.02, 0.01, 0.0, 0.0])
    for k in range(12):
        saved.step(o + 1e-3 * k)
    gp = tmp_path / 'gp.npz'
    saved.save(gp)
    parts = replay_parts(config_file('sim.yaml'), gp=gp)
    assert parts.servo.controller.gp.n_points == saved.gp.n_points > 0
    assert replay_parts(config_file('sim.yaml')).servo.controller.gp.n_points == 0
    values['controller_node']['ros__parameters']['gp_file'] = str(gp)
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump(values))
    assert main(['replay', str(bag), '--params', str(params), '--out', str(tmp_path / 'out')]) == 0
    assert f'names gp_file {gp}, which the node loads at start; the replay starts from an empty GP' in \
        capsys.readouterr().err


@pytest.mark.parametrize('variant, refused, reason', [
    ({'info_size': (1280, 960)}, {'image size': 10}, 'image is 640x480 px, its camera_info 1280x960'),  # a valid K
    ({'edit_image': lambda f: {**f, 'encoding': 'yuv422'}}, {'image encoding'}, "image: encoding 'yuv422' not"),
    ({'edit_image': lambda f: {**f, 'data': f['data'][:1000]}}, {'image data': 10}, 'image: data has 1000 bytes'),
    ({'edit_image': lambda f: {**f, 'header': _header(0)}}, {'image stamp': 10}, 'header stamp 0 ns is not positive'),
    ({'edit_info': lambda f: {**f, 'k': np.zeros(9)}}, {'camera_info': 10, 'image camera_info': 10},
     'camera_info: k focal lengths must be > 0'),
    ({'edit_info': lambda f: {**f, 'd': np.full(len(f['d']), np.nan)}}, {'camera_info': 10, 'image camera_info': 10},
     'camera_info: d has non-finite entries'),
])
def test_refused_images_and_camera_infos_are_counted_by_cause_and_warned(tmp_path, variant, refused, reason):
    """Before: every image dropped with exit 0 and no word (a zero stamp not even counted as an image), and
    refused camera_infos reported as images that "came before any camera_info"."""
    from gpmpc_ros.commands.replay import replay_warnings

    bag = _write_bag(tmp_path / 'in', frames=10, **variant)
    counts = replay(bag, tmp_path / 'out', parts=replay_parts(config_file('sim.yaml')), topics=TOPICS)
    refused = dict.fromkeys(refused, 10) if isinstance(refused, set) else refused
    assert {cause: entry['messages'] for cause, entry in counts['refused'].items()} == refused
    assert {k: v for k, v in counts.items() if k != 'refused'} == {
        'images': 10, 'features': 0, 'commands': 0, 'skipped': sum(refused.values()), 'without_camera_info': 0,
        'out_of_order': {}}
    warnings = replay_warnings(bag, counts, topics=TOPICS)
    assert len(warnings) == len(refused), warnings
    for warning, (cause, n) in zip(warnings, refused.items()):
        which = (f'{n} camera_info messages ({TOPICS["info"]}) were refused' if cause == 'camera_info' else
                 f'{n} of the 10 images ({TOPICS["image"]}) were not perceived ({cause.removeprefix("image ")})')
        assert warning.startswith(f'{bag}: {which}: ') and reason in warning, warning


def test_replay_acts_on_a_resent_frame_once_and_in_stamp_order(tmp_path):
    """A resent image and an IMU sample recorded after its image change nothing."""
    params = config_file('sim.yaml')
    replay(_write_bag(tmp_path / 'clean'), tmp_path / 'out_clean', parts=replay_parts(params), topics=TOPICS)
    counts = replay(_write_bag(tmp_path / 'disordered', disorder=True), tmp_path / 'out_disordered',
                    parts=replay_parts(params), topics=TOPICS)
    assert counts['skipped'] == 1
    clean, disordered = (load_run(tmp_path / name, prefix=PREFIX) for name in ('out_clean', 'out_disordered'))
    np.testing.assert_array_equal(clean.command, disordered.command)
    np.testing.assert_array_equal(clean.heading, disordered.heading)


def test_a_topic_received_far_behind_the_others_is_replayed_in_stamp_order(tmp_path):
    """IMU received 1 s (90 messages) late: before, the 64-message look-ahead handed on most images before
    their IMU (171 of 182 commands zero on a loop bag), without a word."""
    params = config_file('sim.yaml')
    replay(_write_bag(tmp_path / 'clean', odom=True), tmp_path / 'out_clean', parts=replay_parts(params),
           topics=TOPICS)
    counts = replay(_write_bag(tmp_path / 'late', imu_late_ns=10**9, odom=True), tmp_path / 'out_late',
                    parts=replay_parts(params), topics=TOPICS)
    assert counts['out_of_order'] == {}
    clean, late = (load_run(tmp_path / name, prefix=PREFIX) for name in ('out_clean', 'out_late'))
    assert np.count_nonzero(clean.command.any(axis=1)) >= 10  # servoing once the gyro has a heading
    np.testing.assert_array_equal(clean.command, late.command)
    np.testing.assert_array_equal(clean.heading, late.heading)


def test_stamps_going_back_beyond_the_look_ahead_are_counted_and_warned(tmp_path, capsys):
    """Two runs in one bag: the second's stamps start again, so its messages come after later-stamped ones."""
    from gpmpc_ros.cli import main

    bag = _write_bag(tmp_path / 'in', frames=45, restart=25)
    assert main(['replay', str(bag), '--out', str(tmp_path / 'out')]) == 0
    late = json.loads((tmp_path / 'out' / 'summary.json').read_text())['counts']['out_of_order']
    assert sorted(late) == sorted(topic for name, topic in TOPICS.items() if name != 'odom')  # no odometry
    for topic, entry in late.items():
        assert entry['messages'] >= 1 and 0 < entry['max_behind_s'] <= 25 / 30, (topic, entry)
    warnings = capsys.readouterr().err.strip().splitlines()[1:]  # after the one of no odometry
    # the gyro refuses the second run's first stamps as it does live (not after the previous one), and says so
    assert warnings[0].startswith(f'gpmpc replay: warning: {bag}: 16 imu messages (/imu) were refused: stamp ')
    assert warnings[1:] == [f'gpmpc replay: warning: {bag}: {entry["messages"]} {topic} messages replayed after '
                            f'later-stamped ones, up to {entry["max_behind_s"]:.3f} s behind: the topic is out of '
                            'stamp order by more than the look-ahead of 16 messages'
                            for topic, entry in late.items()], warnings


def test_images_before_any_camera_info_are_counted_and_warned(tmp_path, capsys):
    from gpmpc_ros.cli import main

    bag = _write_bag(tmp_path / 'in', frames=10, info_from=4)
    assert main(['replay', str(bag), '--out', str(tmp_path / 'out')]) == 0
    counts = json.loads((tmp_path / 'out' / 'summary.json').read_text())['counts']
    assert (counts['images'], counts['without_camera_info'], counts['features']) == (10, 4, 6)
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f'gpmpc replay: warning: {bag}: 4 of the 10 images (/camera/color/image_raw) came before any camera_info '
        '(/camera/color/camera_info) and were not perceived')


RECORDED = {topic: TopicInfo(msgtype, 10) for topic, msgtype in (
    ('/camera/color/image_raw', 'sensor_msgs/msg/Image'), ('/camera/color/camera_info', 'sensor_msgs/msg/CameraInfo'),
    ('/imu', 'sensor_msgs/msg/Imu'), ('/odom', 'nav_msgs/msg/Odometry'))}


@pytest.mark.parametrize('named, error', [
    ({'imu': '/odom'}, 'bag: --imu-topic /odom is nav_msgs/msg/Odometry, expected sensor_msgs/msg/Imu'),
    ({'info': '/imu'}, 'bag: --info-topic /imu is sensor_msgs/msg/Imu, expected sensor_msgs/msg/CameraInfo'),
    ({'image': '/imu'}, 'bag: --image-topic /imu is sensor_msgs/msg/Imu, expected sensor_msgs/msg/Image'),
    ({'odom': '/camera/color/image_raw'},
     'bag: --odom-topic /camera/color/image_raw is sensor_msgs/msg/Image, expected nav_msgs/msg/Odometry'),
    ({'info': '/nope'}, 'bag: no /nope (--info-topic) to replay (topics: /camera/color/camera_info, '),
    ({'imu': '/nope'}, 'bag: no /nope (--imu-topic) to replay'),
    ({'odom': '/nope'}, 'bag: no /nope (--odom-topic) to replay'),
])
def test_a_named_topic_must_be_in_the_bag_with_its_type(named, error):
    from gpmpc_ros.commands.replay import input_topics
    from gpmpc_ros.io.bags import BagError

    with pytest.raises(BagError) as raised:
        input_topics(Path('bag'), RECORDED, named)
    assert str(raised.value).startswith(error), raised.value


@pytest.mark.parametrize('absent, outcome', [
    ('/camera/color/image_raw', 'bag: no /camera/color/image_raw (--image-topic) to replay'),
    ('/camera/color/camera_info', 'bag: no /camera/color/camera_info (--info-topic) to replay'),
    ('/imu', 'bag: no /imu (--imu-topic): replaying without it, no heading reaches the controller'),
    ('/odom', 'bag: no /odom (--odom-topic): replaying without it, no odometry reaches the controller'),
])
def test_an_absent_default_topic_is_an_error_or_for_imu_and_odometry_a_warning(absent, outcome):
    from gpmpc_ros.commands.replay import input_topics
    from gpmpc_ros.io.bags import BagError

    recorded = {topic: msgtype for topic, msgtype in RECORDED.items() if topic != absent}
    if absent.startswith('/camera'):
        with pytest.raises(BagError, match=re.escape(outcome)):
            input_topics(Path('bag'), recorded, {})
    else:
        topics, warnings = input_topics(Path('bag'), recorded, {})
        assert topics == TOPICS
        assert len(warnings) == 1 and warnings[0].startswith(outcome), warnings


@pytest.mark.parametrize('empty, named, outcome', [
    ('/camera/color/image_raw', {}, 'bag: --image-topic /camera/color/image_raw has no messages to replay'),
    ('/camera/color/camera_info', {}, 'bag: --info-topic /camera/color/camera_info has no messages to replay'),
    ('/imu', {'imu': '/imu'}, 'bag: --imu-topic /imu has no messages to replay'),
    ('/imu', {}, 'bag: /imu (--imu-topic) has no messages: replaying without it, no heading reaches the controller'),
    ('/odom', {}, 'bag: /odom (--odom-topic) has no messages: replaying without it, no odometry reaches the'),
])
def test_an_input_topic_without_messages_is_an_error_or_for_a_default_imu_or_odometry_a_warning(empty, named,
                                                                                                  outcome):
    from gpmpc_ros.commands.replay import input_topics
    from gpmpc_ros.io.bags import BagError

    recorded = {**RECORDED, empty: TopicInfo(RECORDED[empty].msgtype, 0)}
    if 'replaying without it' in outcome:
        topics, warnings = input_topics(Path('bag'), recorded, named)
        assert topics == TOPICS
        assert len(warnings) == 1 and warnings[0].startswith(outcome), warnings
    else:
        with pytest.raises(BagError, match='^' + re.escape(outcome) + '$'):
            input_topics(Path('bag'), recorded, named)


def _without_messages(src, dst, topic):
    """A copy of bag `src` whose `topic` is listed but holds no messages (a recording that got none)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from gpmpc_ros.io.bags import bag_topics, read_cdr

    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {t: writer.add_connection(t, info.msgtype, typestore=TYPESTORE)
                       for t, info in bag_topics(src).items()}
        for m in read_cdr(src):
            if m.topic != topic:
                writer.write(connections[m.topic], m.timestamp, m.msg)
    return dst


@pytest.mark.parametrize('empty', ['/camera/color/image_raw', '/camera/color/camera_info'])
def test_the_cli_refuses_an_image_or_camera_info_topic_without_messages(tmp_path, capsys, empty):
    """Before: exit 0 and a complete-looking summary of 0 images (the images without camera_info dropped)."""
    from gpmpc_ros.cli import main

    bag = _without_messages(_write_bag(tmp_path / 'full', frames=3), tmp_path / 'in', empty)
    assert main(['replay', str(bag), '--out', str(tmp_path / 'out')]) == 2
    option = '--image-topic' if empty.endswith('image_raw') else '--info-topic'
    assert capsys.readouterr().err.strip().splitlines() == [
        f'gpmpc replay: error: {bag}: {option} {empty} has no messages to replay']
    assert not (tmp_path / 'out').exists()


def test_the_cli_warns_of_an_absent_default_input_and_refuses_a_wrong_topic(tmp_path, capsys):
    from gpmpc_ros.cli import main

    bag = _write_bag(tmp_path / 'in', frames=3)  # IMU, camera info and images: no odometry
    assert main(['replay', str(bag), '--imu-topic', '/camera/color/camera_info', '--out', str(tmp_path / 'bad')]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f'gpmpc replay: error: {bag}: --imu-topic /camera/color/camera_info is sensor_msgs/msg/CameraInfo, '
        'expected sensor_msgs/msg/Imu']
    assert not (tmp_path / 'bad').exists()
    assert main(['replay', str(bag), '--out', str(tmp_path / 'out')]) == 0
    assert capsys.readouterr().err.strip().splitlines() == [
        f'gpmpc replay: warning: {bag}: no /odom (--odom-topic): replaying without it, no odometry reaches the '
        'controller, so every replayed command is zero']
    # 0.1 s of IMU, within the gyro's still period: no heading, θ NaN, null in strict JSON
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text(),
                         parse_constant=lambda name: pytest.fail(f'non-standard literal {name}'))
    assert summary['counts']['images'] == 3 and summary['replayed']['final_state']['theta'] is None


#: Parameters files: sim.yaml with one value changed (node, parameter, value).
BAD_PARAMS = {'bad_horizon': ('controller_node', 'horizon', -3), 'bad_gyro': ('gyro_node', 'bias_duration', -1.0),
              'bad_tag': ('perception_node', 'tag_id', -5), 'bad_timeout': ('controller_node', 'timeout', 'abc'),
              'typo': ('controller_node', 'horizn', 5)}


@pytest.mark.parametrize('args, error', [
    # values refused as the nodes refuse them, naming the file, the node, the parameter and the range
    (['--params', '{bad_horizon}'],
     '{bad_horizon}: controller_node: parameter horizon=-3 not allowed, expected an integer in [1, 200]'),
    # perception's and the gyro's values too, before any output (before, after the output was made)
    (['--params', '{bad_gyro}'], '{bad_gyro}: gyro_node: parameter bias_duration=-1.0 not allowed, expected a float '
                                 'in [0, 60]'),
    (['--params', '{bad_tag}'], '{bad_tag}: perception_node: parameter tag_id=-5 not allowed, expected an integer in '
                                '[-1, 586]'),
    # before, a TypeError's traceback
    (['--params', '{bad_timeout}'], "{bad_timeout}: controller_node: parameter timeout='abc' not allowed, expected a "
                                    "float in [0.01, 5]"),
    # before, the default horizon without a word
    (['--params', '{typo}'], '{typo}: controller_node: unknown parameter(s) horizn; controller_node declares: Q, R,'),
    (['--publish', '--image-topic', '/x'], '--publish plays the bag as recorded: --image-topic does'),
    (['--publish', '--params', '{bad_horizon}'], '--publish plays the bag as recorded: --params'),
    (['--topics', '/imu'], '--topics applies only with --publish'),
    (['--all-topics'], '--all-topics applies only with --publish'),
    (['--publish', '--topics', '/imu', '/nope'], '{bag}: no /nope (--topics) to play (topics: /camera/color/camera_info'),
    (['--out', '{tmp}/afile/sub'], '{tmp}/afile/sub: {tmp}/afile exists and is not a directory'),
    # before, the default topic replayed without a word
    (['--image-topic', ''], "--image-topic: must be a topic name, got ''"),
    (['--gp', '{tmp}/none.npz'], '{tmp}/none.npz: '),
    (['--publish', '--gp', '{tmp}/none.npz'], '--publish plays the bag as recorded: --gp does not apply'),
    (['--publish', '--odom-topic', ' '], "--odom-topic: must be a topic name, got ' '"),
])
def test_bad_options_are_one_line_naming_them_before_any_output(tmp_path, capsys, args, error):
    from gpmpc_ros.cli import main

    fill = {'tmp': tmp_path, 'bag': tmp_path / 'in'}
    for name, (node, parameter, value) in BAD_PARAMS.items():
        values = yaml.safe_load(config_file('sim.yaml').read_text())
        values[node]['ros__parameters'][parameter] = value
        fill[name] = tmp_path / f'{name}.yaml'
        fill[name].write_text(yaml.safe_dump(values))
    (tmp_path / 'afile').write_text('')
    bag = _write_bag(fill['bag'], frames=1)
    argv = ['replay', str(bag), *(a.format(**fill) for a in args)]
    assert main(argv if '--out' in args or '--publish' in args else [*argv, '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('gpmpc replay: error: ' + error.format(**fill)), err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(['afile', 'in', *(f'{n}.yaml' for n in BAD_PARAMS)])


def test_sigterm_ends_publish_as_quietly_as_ctrl_c(tmp_path):
    """rclpy's handlers shut the context down under a publish in flight: RCLError, a traceback."""
    import signal
    import subprocess
    import sys
    import time

    bag = tmp_path / 'chatter'
    with BagWriter(bag) as writer:
        for k in range(600):  # 60 s at 10 Hz
            writer.write('/chatter', 'std_msgs/msg/String', 10**9 + k * 10**8, T['std_msgs/msg/String'](data='hi'))
    play = subprocess.Popen([sys.executable, '-m', 'gpmpc_ros.cli', 'replay', str(bag), '--publish'],
                            stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 60.0
    while not any(' messages' in line for line in lines) and time.monotonic() < deadline:  # publishing
        lines.append(play.stderr.readline())
    play.send_signal(signal.SIGTERM)
    _, err = play.communicate(timeout=30)
    err = ''.join(lines) + err
    assert play.returncode == 0, err
    assert 'Traceback' not in err and '[replay] interrupted' in err, err


PLAYED = {'/clock': 'rosgraph_msgs/msg/Clock', '/imu': 'sensor_msgs/msg/Imu', '/odom': 'nav_msgs/msg/Odometry',
          '/camera/color/image_raw': 'sensor_msgs/msg/Image', '/sim/ground_truth': 'nav_msgs/msg/Odometry'}
NOT_PLAYED = {'/cmd_vel': 'geometry_msgs/msg/Twist', '/mobile_base/commands/velocity': 'geometry_msgs/msg/Twist',
              '/gpmpc/command': 'geometry_msgs/msg/TwistStamped', '/gpmpc/feature': 'geometry_msgs/msg/PointStamped',
              '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}


@pytest.mark.parametrize('options, played', [
    ({}, PLAYED),  # inputs and /clock: no recorded command drives the robot, no recorded output mixes with the live
    ({'everything': True}, {**PLAYED, **NOT_PLAYED}),
    ({'only': ['/imu', '/cmd_vel']}, {'/imu': PLAYED['/imu'], '/cmd_vel': NOT_PLAYED['/cmd_vel']}),
])
def test_publish_plays_the_inputs_and_clock_unless_told_otherwise(options, played):
    from gpmpc_ros.commands.replay import publish_topics

    recorded = {topic: TopicInfo(msgtype, 1) for topic, msgtype in {**PLAYED, **NOT_PLAYED}.items()}
    assert publish_topics(Path('bag'), recorded, **options) == (played, sorted(set(recorded) - set(played)))


@pytest.mark.parametrize('options', [[], ['--all-topics']])
def test_publish_leaves_recorded_commands_out_or_ends_them_with_a_zero(tmp_path, ros, options):
    """Before, a played bag's /cmd_vel drove the robot, and Ctrl-C left its last non-zero command in force."""
    import signal
    import subprocess
    import sys

    from rclpy.qos import QoSProfile

    from rclpy_helpers import spin_until

    bag = tmp_path / 'commands'
    vec = T['geometry_msgs/msg/Vector3']
    with BagWriter(bag) as writer:
        for k in range(600):  # 60 s at 10 Hz
            ns = 10**9 + k * 10**8
            writer.write('/chatter', 'std_msgs/msg/String', ns, T['std_msgs/msg/String'](data='hi'))
            writer.write('/cmd_vel', 'geometry_msgs/msg/Twist', ns + 1, T['geometry_msgs/msg/Twist'](
                linear=vec(x=0.2, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=-0.05)))
    from geometry_msgs.msg import Twist
    from std_msgs.msg import String

    _, executor, probe = ros
    chatter, commands = [], []
    probe.create_subscription(String, '/chatter', chatter.append, QoSProfile(depth=10))
    probe.create_subscription(Twist, '/cmd_vel', lambda m: commands.append((m.linear.x, m.angular.z)),
                              QoSProfile(depth=10))
    play = subprocess.Popen([sys.executable, '-m', 'gpmpc_ros.cli', 'replay', str(bag), '--publish', *options],
                            stderr=subprocess.PIPE, text=True)
    try:
        assert spin_until(executor, lambda: len(chatter) >= 5, timeout_s=30.0)
        play.send_signal(signal.SIGINT)
        _, err = play.communicate(timeout=30)
    finally:
        play.kill()
    spin_until(executor, lambda: False, timeout_s=1.0)  # what is still on its way
    assert play.returncode == 0, err
    if options:
        assert commands[:-1] and set(commands[:-1]) == {(0.2, -0.05)} and commands[-1] == (0.0, 0.0), commands
        assert '[replay] sent a zero command on /cmd_vel' in err, err
    else:
        assert commands == []
        assert '[replay] left out (--topics or --all-topics play them): /cmd_vel' in err, err


@pytest.mark.parametrize('end', [BagError('bag: damaged bag: read 3 of the 5 messages its index lists'),
                                 RuntimeError('any other error'), KeyboardInterrupt()])
def test_publish_ends_a_played_command_topic_with_a_zero_however_the_playing_ends(ros, monkeypatch, end):
    """Before, only Ctrl-C and SIGTERM sent the zero: a damaged bag's error left its last command in force."""
    from geometry_msgs.msg import Twist
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message

    from gpmpc_ros.commands import replay as command
    from gpmpc_ros.io.bags import BagMessage
    from rclpy_helpers import spin_until

    _, executor, probe = ros
    commands = []
    probe.create_subscription(Twist, '/cmd_vel', lambda m: commands.append((m.linear.x, m.angular.z)),
                              QoSProfile(depth=10))
    moving = Twist()
    moving.linear.x, moving.angular.z = 0.2, -0.2

    def read_cdr(bag, *, topics):
        """The bag's commands until the probe has one, then the end."""
        for k in range(100):
            yield BagMessage('/cmd_vel', 'geometry_msgs/msg/Twist', 10**9 + k * 10**8, serialize_message(moving))
            if spin_until(executor, lambda: commands, timeout_s=0.1):
                break
        raise end

    monkeypatch.setattr(command, 'read_cdr', read_cdr)
    played = {'/cmd_vel': 'geometry_msgs/msg/Twist'}
    if isinstance(end, KeyboardInterrupt):
        assert command.publish(Path('bag'), topics=played) == 0
    else:
        with pytest.raises(type(end)):
            command.publish(Path('bag'), topics=played)
    spin_until(executor, lambda: commands[-1] == (0.0, 0.0), timeout_s=5.0)
    assert (0.2, -0.2) in commands and commands[-1] == (0.0, 0.0), commands


def test_sigterm_ends_a_replay_as_ctrl_c_does_leaving_no_partial_output(tmp_path, monkeypatch, capsys):
    """Before, SIGTERM (a CI timeout) killed it, leaving a replay_bag that made the next run refuse the --out."""
    import os
    import signal

    from gpmpc_ros.cli import main
    from gpmpc_ros.commands import replay as command

    def replay_then_sigterm(*args, **kwargs):
        counts = command_replay(*args, **kwargs)   # the output bag written
        os.kill(os.getpid(), signal.SIGTERM)
        return counts

    command_replay = command.replay
    monkeypatch.setattr(command, 'replay', replay_then_sigterm)
    bag, out = _write_bag(tmp_path / 'in', frames=3), tmp_path / 'out'
    previous = signal.signal(signal.SIGTERM, signal.SIG_IGN)   # what it was: ignored, not this test run killed
    try:
        assert main(['replay', str(bag), '--out', str(out)]) == 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert capsys.readouterr().err.strip().splitlines()[-1] == 'gpmpc replay: interrupted'
    assert not out.exists()


def test_a_still_period_in_which_the_robot_moved_is_warned_of(tmp_path):
    """Before, a loop bag replayed with the robot's YAML (a 2 s still period, the robot moving from frame 0) gave
    every command zero, exit 0 and no word."""
    from gpmpc_ros.commands.replay import replay_warnings

    bag = _write_bag(tmp_path / 'in', frames=45, still_frames=0, odom=True)
    counts = replay(bag, tmp_path / 'out', parts=replay_parts(config_file('sim.yaml')), topics=TOPICS)
    assert counts['refused']['gyro still period']['messages'] >= 1
    warnings = [w for w in replay_warnings(bag, counts, topics=TOPICS) if 'still period' in w]
    assert len(warnings) == 1 and warnings[0].startswith(f"{bag}: the gyro's still period ({TOPICS['imu']}) was "
                                                         'refused'), warnings
