"""The four-process loop over real DDS, lock-step: from the paper's experiment start to its tolerance."""
import re

import pytest

from gpmpc_ros.commands.loop import JUDGED_TOPICS, NodeLaunch, own_domain, run_loop
from gpmpc_ros.commands.replay import compare_commands, replay, replay_parts


@pytest.mark.parametrize('sim_seed', [0, 4])   # 4: with C = 2 still 0.02-0.06 off at 40 s
def test_experiment_loop_reaches_tolerance_inside_the_box(tmp_path, sim_seed):
    result = run_loop(scenario='experiment', kind='gpmpc', duration_s=40.0, out=tmp_path,
                      stop_when_reached_s=1.0, progress=False, overrides={'sim_robot_node': {'seed': sim_seed}})
    s = result.summary
    assert result.died == []
    assert s['final_in_tolerance'], s
    assert s['box_violations'] == 0, s
    assert s['converged']
    for name in ('trajectory.png', 'errors.png', 'commands.png', 'summary.json'):
        assert (tmp_path / name).is_file()


def test_real_time_servoing_is_timed_from_the_first_feature(tmp_path):
    # perception starts 6 s late, past the whole 3 s duration: the run still servos for 3 s
    late = NodeLaunch(prefix=('sh', '-c', 'sleep 6; exec "$0" "$@"'))
    result = run_loop(scenario='experiment', duration_s=3.0, out=tmp_path, real_time=True, progress=False,
                      launch={'perception_node': late})
    s = result.summary
    assert result.died == []
    assert s['duration_s'] >= 2.5, s
    assert s['commands'] >= 30, s


def test_a_loop_can_record_only_what_it_judges(tmp_path, monkeypatch):
    import os

    from gpmpc_ros.io.bags import read_messages

    monkeypatch.delenv('ROS_LOG_DIR')  # conftest's: the loop's own choice is tested here
    result = run_loop(scenario='experiment', duration_s=2.0, out=tmp_path, progress=False, record_only=JUDGED_TOPICS)
    assert result.died == []
    assert {m.topic for m in read_messages(result.bag)} == {'/gpmpc/feature', '/gpmpc/heading', '/gpmpc/command',
                                                           '/diagnostics'}
    assert result.summary['commands'] >= 30, result.summary
    # The nodes' rcl logs, not in ~/.ros/log (beside them the in-process recorder's, when this process's rcl
    # logging started in this run)
    logs = [p for p in (tmp_path / 'ros_log').glob('*.log') if not p.name.startswith(f'python_{os.getpid()}_')]
    assert len(logs) == 4, logs


@pytest.mark.parametrize('layout', ['pip', 'colcon', 'ament index only', 'none'])
def test_installed_config_and_node_scripts_are_found_in_each_layout(tmp_path, monkeypatch, layout):
    """Before, pip's share/ needed AMENT_PREFIX_PATH, and colcon's lib/gpmpc_ros was never searched."""
    import sys

    import gpmpc_ros.commands.loop as loop

    prefix, interpreter = tmp_path / 'prefix', tmp_path / 'venv'
    site = prefix / 'lib' / 'python3.11' / 'site-packages'
    script_dir = prefix / ('bin' if layout == 'pip' else 'lib/gpmpc_ros')
    monkeypatch.setattr(loop, 'PACKAGE_ROOT', site if layout in ('pip', 'colcon') else tmp_path / 'src')
    monkeypatch.setattr(sys, 'prefix', str(prefix if layout == 'pip' else interpreter))
    monkeypatch.setattr(sys, 'executable', str(script_dir / 'python' if layout == 'pip' else interpreter / 'bin' / 'python'))
    monkeypatch.setenv('PATH', str(tmp_path / 'empty'))
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    if layout == 'ament index only':  # e.g. a symlink install: the code elsewhere, ament_index knows the prefix
        monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
        (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
        (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'gpmpc_ros').touch()
    config, script = prefix / 'share' / 'gpmpc_ros' / 'config' / 'sim.yaml', script_dir / 'gpmpc_probe_node'
    if layout != 'none':
        config.parent.mkdir(parents=True)
        config.write_text('{}')
        script.parent.mkdir(parents=True)
        script.write_text('#!/bin/sh\n')
        script.chmod(0o755)
        assert loop.config_file('sim.yaml') == config
        assert loop.node_executable('gpmpc_probe_node') == str(script)
    else:
        with pytest.raises(FileNotFoundError, match=re.escape(
                f'sim.yaml: not found in {tmp_path}/src/config, {interpreter}/share/gpmpc_ros/config;')):
            loop.config_file('sim.yaml')
        with pytest.raises(FileNotFoundError, match=re.escape(
                f'gpmpc_probe_node: console script not found on PATH nor in {interpreter}/bin, '
                f'{interpreter}/lib/gpmpc_ros;')):
            loop.node_executable('gpmpc_probe_node')


@pytest.mark.parametrize('chosen, log_dir', [({}, 'OUT/ros_log'), ({'ROS_LOG_DIR': '/logs'}, '/logs'),
                                             ({'ROS_HOME': '/home/ros'}, None), ({'ROS_LOG_DIR': ''}, 'OUT/ros_log')])
def test_node_rcl_logs_go_into_the_run_unless_the_user_chose(tmp_path, monkeypatch, chosen, log_dir):
    """Before, every node wrote its rcl log file into ~/.ros/log."""
    from gpmpc_ros.commands.loop import node_environment

    for var in ('ROS_LOG_DIR', 'ROS_HOME'):
        monkeypatch.delenv(var, raising=False)
    for var, value in chosen.items():
        monkeypatch.setenv(var, value)
    env = node_environment(tmp_path)
    assert env.get('ROS_LOG_DIR') == (log_dir.replace('OUT', str(tmp_path)) if log_dir else None)
    assert env['PYTHONUNBUFFERED'] == '1'


@pytest.mark.parametrize(('pattern', 'message'), [
    ('(', r"record_only: '\(' is not a regular expression"),
    # Before, the loop waited 60 s for a feature it did not record and blamed the tag's visibility.
    ('^/cmd_vel$', r'must match /gpmpc/feature, /gpmpc/heading, /gpmpc/command: the loop follows'),
    ('feature|command', r'must match /gpmpc/heading:'),
])
def test_a_bad_record_only_pattern_is_refused_before_anything_starts(tmp_path, pattern, message):
    with pytest.raises(ValueError, match=message):
        run_loop(duration_s=1.0, out=tmp_path / 'run', progress=False, record_only=pattern)
    assert not (tmp_path / 'run').exists()


def test_a_lock_step_recording_replays_to_the_same_commands(tmp_path):
    """The recorder sees the run from frame 0 and the gyro the same IMU samples: replay = run."""
    bag = tmp_path / 'bag'
    result = run_loop(scenario='experiment', duration_s=4.0, out=tmp_path / 'run', record=bag, progress=False)
    assert result.died == []
    topics = {'image': '/camera/color/image_raw', 'info': '/camera/color/camera_info', 'imu': '/imu',
              'odom': '/odom'}
    replay(bag, tmp_path / 'replay', parts=replay_parts(tmp_path / 'run' / 'params.yaml'), topics=topics)
    diff = compare_commands(tmp_path / 'replay')
    assert diff['matched'] == diff.get('recorded') >= 100, diff
    assert diff['max_abs_diff_v'] == diff['max_abs_diff_w'] == 0.0, diff


def test_nodes_stop_when_the_loop_process_is_killed(tmp_path, process_running):
    import os
    import signal
    import subprocess
    import sys
    import time

    script = ('import sys\nfrom pathlib import Path\nfrom gpmpc_ros.commands.loop import run_loop\n'
              'if __name__ == "__main__":\n'
              '    run_loop(duration_s=1e5, real_time=True, out=Path(sys.argv[1]), progress=False)\n')
    loop = subprocess.Popen([sys.executable, '-c', script, str(tmp_path)], env={**os.environ, 'PYTHONUNBUFFERED': '1'})
    deadline = time.monotonic() + 60.0
    nodes: list[int] = []
    while len(nodes) < 4 and time.monotonic() < deadline:
        time.sleep(0.5)
        nodes = [int(c) for task in os.listdir(f'/proc/{loop.pid}/task')
                 for c in open(f'/proc/{loop.pid}/task/{task}/children').read().split()]
        nodes = [pid for pid in nodes if 'multiprocessing' not in open(f'/proc/{pid}/cmdline').read()]
    assert len(nodes) == 4, nodes
    loop.send_signal(signal.SIGKILL)  # no clean stop of its nodes
    loop.wait()
    deadline = time.monotonic() + 20.0
    while any(map(process_running, nodes)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(map(process_running, nodes)), [open(f'/proc/{p}/cmdline').read() for p in nodes if process_running(p)]


@pytest.mark.parametrize('heading_stamp, stops_at_once', [(1.0, True), (1.1, False)])
def test_the_loop_judges_the_tolerance_on_one_frame_s_feature_and_heading(heading_stamp, stops_at_once):
    """The recorder's latest heading can be another frame's; a mixed pair is no evidence of the target."""
    from types import SimpleNamespace

    from geometry_msgs.msg import PointStamped, Vector3Stamped
    from rclpy.serialization import serialize_message

    from gpmpc_ros.commands.loop import _supervise
    from gpmpc_ros.core.controller import ControllerConfig

    config = ControllerConfig.experiment()
    feature, heading = PointStamped(), Vector3Stamped()
    feature.header.stamp.sec = 1
    feature.point.x, feature.point.y = config.o_star[:2]
    heading.header.stamp.sec, heading.header.stamp.nanosec = int(heading_stamp), round(heading_stamp % 1 * 1e9)
    recorder = SimpleNamespace(latest={'/gpmpc/feature': (0, serialize_message(feature)),
                                       '/gpmpc/heading': (0, serialize_message(heading))})
    polls = []

    def hook(nodes, recorder):  # ends the run after five polls
        polls.append(1)
        return len(polls) > 5

    ending = _supervise(SimpleNamespace(died=lambda: []), recorder, config, duration_s=10.0, real_time=False,
                        stop_when_reached_s=0.0, progress=False, hook=hook)
    assert ending.reason == ('tolerance reached' if stops_at_once else 'hook'), len(polls)


def test_a_loop_without_a_feature_gives_up_and_says_why(tmp_path, monkeypatch, capsys):
    import gpmpc_ros.commands.loop as loop

    # Long enough for every node to come up on a loaded machine: the message then blames the tag.
    monkeypatch.setattr(loop, 'START_UP_LIMIT_S', 20.0)
    # The sim refuses a start pose with the tag out of view: perception looks for another tag instead.
    result = run_loop(scenario='experiment', duration_s=5.0, out=tmp_path, progress=False,
                      overrides={'perception_node': {'tag_id': 1}})
    assert result.died == []
    assert not result.summary['converged']
    assert 'is the tag in view' in capsys.readouterr().err


@pytest.mark.parametrize('args, error', [
    (['--duration', '-1'], '--duration: must be > 0, got -1.0'),
    (['--duration', '0'], '--duration: must be > 0, got 0.0'),
    (['--duration', 'nan'], '--duration: must be a finite number > 0, got nan'),
    (['--duration', 'inf'], '--duration: must be a finite number > 0, got inf'),
    (['--stop-when-reached', '-1'], '--stop-when-reached: must be >= 0, got -1.0'),
    (['--domain-id', '-1'], '--domain-id: must be >= 0 and <= 232, got -1'),
    (['--domain-id', '233'], '--domain-id: must be >= 0 and <= 232, got 233'),
    (['--record-only', '^/odom$'], "--record-only: '^/odom$' must match /gpmpc/feature, /gpmpc/heading, "
                                   "/gpmpc/command: the loop follows and judges the run by them (e.g. "
                                   "'^(/gpmpc/feature|/gpmpc/heading|/gpmpc/command|/diagnostics)$')"),
])
def test_bad_options_are_one_line_before_anything_starts(tmp_path, capsys, args, error):
    from gpmpc_ros.cli import main

    assert main(['loop', '--out', str(tmp_path / 'run'), *args]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f'gpmpc loop: error: {error}']
    assert not (tmp_path / 'run').exists()


@pytest.mark.parametrize('case', ['existing bag', 'file in the output path', 'file in the bag path'])
def test_unusable_paths_are_refused_before_anything_is_written(tmp_path, case):
    (tmp_path / 'afile').write_text('')
    (tmp_path / 'rec1').mkdir()
    out, record, error = tmp_path / 'run', None, None
    if case == 'existing bag':
        record, error = tmp_path / 'rec1', f'{tmp_path}/rec1: exists already; record to a new path'
    elif case == 'file in the output path':
        out, error = tmp_path / 'afile' / 'run', f'{tmp_path}/afile/run: {tmp_path}/afile exists and is not a directory'
    else:
        record, error = tmp_path / 'afile' / 'bag', f'{tmp_path}/afile: {tmp_path}/afile exists and is not a directory'
    with pytest.raises(ValueError) as raised:
        run_loop(duration_s=1.0, out=out, record=record, progress=False)
    assert str(raised.value) == error
    assert sorted(p.name for p in tmp_path.iterdir()) == ['afile', 'rec1'] and not any((tmp_path / 'rec1').iterdir())


@pytest.mark.parametrize('heading_z', [None, float('nan')])  # none yet; the gyro's still period
def test_progress_says_the_loop_waits_for_a_heading_instead_of_printing_nan(capsys, heading_z):
    from types import SimpleNamespace

    from geometry_msgs.msg import PointStamped, Vector3Stamped
    from rclpy.serialization import serialize_message

    from gpmpc_ros.commands.loop import _supervise
    from gpmpc_ros.core.controller import ControllerConfig

    feature = PointStamped()
    feature.header.stamp.sec = 1
    latest = {'/gpmpc/feature': (0, serialize_message(feature))}
    if heading_z is not None:
        heading = Vector3Stamped()
        heading.header.stamp.sec, heading.vector.z = 1, heading_z
        latest['/gpmpc/heading'] = (0, serialize_message(heading))
    polls = []

    def hook(nodes, recorder):  # past the first progress line, 2 s in
        polls.append(1)
        return len(polls) > 25

    _supervise(SimpleNamespace(died=lambda: []), SimpleNamespace(latest=latest), ControllerConfig.experiment(),
               duration_s=10.0, real_time=False, stop_when_reached_s=None, progress=True, hook=hook)
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines and all("θ: waiting for the gyro's first heading" in line and 'nan' not in line for line in lines), lines


@pytest.mark.parametrize('pid', [0, 57, 99, 4321])
@pytest.mark.parametrize('shell', [None, '', '0', 'x'])
def test_a_loop_s_own_domain_comes_from_its_pid(pid, shell):
    assert own_domain(pid, shell) == 120 + pid % 100


@pytest.mark.parametrize('pid', [0, 57, 99, 4321])
def test_a_loop_s_own_domain_is_never_the_shell_s(pid):
    """Before, a loop whose pid gave the shell's ROS_DOMAIN_ID ran its nodes on it."""
    shell = str(120 + pid % 100)
    domain = own_domain(pid, shell)
    assert domain != int(shell) and 120 <= domain <= 219


@pytest.mark.parametrize('silent', [(), ('controller_node',), ('sim_robot_node', 'perception_node', 'gyro_node',
                                                                  'controller_node')])
def test_a_loop_without_a_feature_names_the_nodes_that_have_not_come_up(monkeypatch, capsys, silent):
    """Before, a controller still starting (cold numba caches, loaded machine) after 60 s was put down to the
    tag: "is the tag in view of the start pose?"."""
    from types import SimpleNamespace

    import gpmpc_ros.commands.loop as loop
    from gpmpc_ros.core.controller import ControllerConfig

    outputs = {'sim_robot_node': ('/camera/color/camera_info', '/odom', '/imu'),
               'perception_node': ('/gpmpc/feature', '/gpmpc/corners'), 'gyro_node': ('/gpmpc/heading',),
               'controller_node': ('/cmd_vel', '/gpmpc/command', '/diagnostics')}
    monkeypatch.setattr(loop, 'START_UP_LIMIT_S', 0.3)
    up = [topic for node, topics in outputs.items() if node not in silent for topic in topics]
    recorder = SimpleNamespace(latest={}, counts=dict.fromkeys(up, 0), records=lambda topic: True)
    ending = loop._supervise(SimpleNamespace(died=lambda: []), recorder, ControllerConfig.experiment(),
                             duration_s=10.0, real_time=False, stop_when_reached_s=None, progress=False, hook=None)
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert ending == loop.Ending('no feature') and line.startswith('[loop] no feature after 0 s of wall time: ')
    assert ('is the tag in view' in line) == (not silent), line
    for node, topics in outputs.items():
        named = f'{node} has not come up (nothing publishes {", ".join(topics)} yet; see {node}.log)'
        assert (named in line) == (node in silent), line
