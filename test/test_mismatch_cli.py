"""`gpmpc mismatch` end to end: MCAP bags written with rosbags, damaged bags, real recordings."""
import json
import math
import os
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from gpmpc_ros.analysis.mismatch import analyse
from gpmpc_ros.analysis.recording import TopicNames, load_recording, write_recording
from gpmpc_ros.analysis.report import write_report
from gpmpc_ros.analysis.synthetic import scenario_recording, scenarios
from gpmpc_ros.cli import main
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.bags import TYPESTORE, BagError, BagWriter, read_messages

SCENARIOS = {s.name: s for s in scenarios()}
REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get('GPMPC_SHARED_DATA', REPO.parent / 'shared' / 'data')) / 'real_robots'
REPORT = {'report.json', 'report.md', 'corrected_sim.yaml', 'overlay.png', 'residuals.png'}
WALL_NS = 1_797_598_404 * 10**9  # a receive time on the wall clock, as `gpmpc loop` records it


def _strict_json(text: str) -> object:
    """json.loads that rejects NaN and Infinity, as jq and JavaScript do."""
    def reject(constant: str) -> None:
        raise ValueError(f'not strict JSON: {constant}')
    return json.loads(text, parse_constant=reject)


def _loop_like_bag(path: Path, duration_s: float = 5.0, *, stamped_commands: bool = True) -> Path:
    """A bag as `gpmpc loop` records one: header stamps on sim time from 1 s, receive times on the wall
    clock, /cmd_vel an unstamped Twist and (`stamped_commands`) /gpmpc/command the same commands stamped."""
    sim = path.parent / f'{path.name}_sim'
    write_recording(sim, scenario_recording(SCENARIOS['none'], 0, duration_s=duration_s), start_ns=10**9)
    T = TYPESTORE.types
    with BagWriter(path) as bag:
        for m in read_messages(sim):
            bag.write(m.topic, m.msgtype, WALL_NS + m.timestamp, m.msg)
            if m.topic == '/cmd_vel' and stamped_commands:
                stamp = T['builtin_interfaces/msg/Time'](sec=m.timestamp // 10**9, nanosec=m.timestamp % 10**9)
                command = T['geometry_msgs/msg/TwistStamped'](
                    header=T['std_msgs/msg/Header'](stamp=stamp, frame_id='base_link'), twist=m.msg)
                bag.write('/gpmpc/command', 'geometry_msgs/msg/TwistStamped', WALL_NS + m.timestamp, command)
    return path


@pytest.fixture(scope='module')
def lag_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp('bags') / 'lag'
    write_recording(bag, scenario_recording(SCENARIOS['first_order_lag'], 3, duration_s=30.0))
    return bag


def test_bag_round_trip_keeps_streams(tmp_path: Path) -> None:
    recording = scenario_recording(SCENARIOS['pair'], 0, duration_s=5.0)
    write_recording(tmp_path / 'bag', recording)
    back = load_recording(tmp_path / 'bag')
    for name in ('cmd', 'odom', 'imu'):
        a, b = getattr(recording, name), getattr(back, name)
        np.testing.assert_allclose(b.t, a.t - recording.cmd.t[0], atol=1e-9)
        np.testing.assert_allclose(b.values, a.values)


def test_cli_writes_complete_report_and_usable_config(lag_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / 'report'
    assert main(['mismatch', str(lag_bag), '--out', str(out)]) == 0
    report = json.loads((out / 'report.json').read_text())
    assert [e['name'] for e in report['effects']] == ['first_order_lag']
    assert {p.name for p in out.iterdir()} == REPORT
    assert Path(report['corrected_sim']) == out / 'corrected_sim.yaml'
    config = PlantConfig.from_dict(yaml.safe_load((out / 'corrected_sim.yaml').read_text()))
    assert config.linear.time_constant_s == pytest.approx(0.04, rel=0.25)
    # The corrected simulator as reference: nothing left to name.
    again = tmp_path / 'again'
    assert main(['mismatch', str(lag_bag), '--sim', str(out / 'corrected_sim.yaml'), '--out', str(again)]) == 0
    assert [e['name'] for e in json.loads((again / 'report.json').read_text())['effects']] == []


@pytest.mark.parametrize('damage', ['empty', 'truncated', 'text', 'missing'])
def test_damaged_bag_is_one_error_line_and_no_report(lag_bag: Path, tmp_path: Path, damage: str,
                                                     capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / 'bad.mcap'
    mcap = next(lag_bag.glob('*.mcap'))
    if damage == 'empty':
        bad.write_bytes(b'')
    elif damage == 'truncated':
        bad.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])
    elif damage == 'text':
        bad.write_text('not a bag\n')
    out = tmp_path / 'out'
    assert main(['mismatch', str(bad), '--out', str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]
    assert not out.exists()


def test_missing_commands_suggest_the_odometry_reference(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    recording = scenario_recording(SCENARIOS['none'], 0, duration_s=5.0)
    recording.cmd = None
    write_recording(tmp_path / 'bag', recording)
    assert main(['mismatch', str(tmp_path / 'bag'), '--out', str(tmp_path / 'out')]) != 0
    assert '--cmd-topic' in capsys.readouterr().err


@pytest.mark.skipif(not REAL.is_dir(), reason=f'shared real recordings not found at {REAL}')
def test_real_jackal_recording(tmp_path: Path) -> None:
    out = tmp_path / 'jackal'
    assert main(['mismatch', str(REAL / 'jackal_odom_imu.bag'), '--reference', 'odom-yaw-rate',
                 '--out', str(out)]) == 0
    report = json.loads((out / 'report.json').read_text())
    assert report['mismatch_found']
    assert report['fit']['gyro']['heldout_rmse_after'] < report['fit']['gyro']['heldout_rmse_before']


@pytest.mark.parametrize('where', ['cwd', 'existing', 'previous report', 'new nested'])
def test_out_keeps_what_the_command_did_not_write(lag_bag: Path, tmp_path: Path, where: str,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / 'a' / 'b' if where == 'new nested' else tmp_path / 'out'
    mine: set[str] = set()
    if where != 'new nested':
        out.mkdir()
        (out / 'data.txt').write_text('keep\n')
        (out / 'keepdir').mkdir()
        (out / 'keepdir' / 'thesis.tex').write_text('keep\n')
        mine = {'data.txt', 'keepdir'}
    if where == 'previous report':
        (out / 'report.md').write_text('old\n')
        (out / 'report.json').write_text('{}')
    if where == 'cwd':
        monkeypatch.chdir(out)
    assert main(['mismatch', str(lag_bag), '--out', '.' if where == 'cwd' else str(out)]) == 0
    assert {p.name for p in out.iterdir()} == REPORT | mine  # no staging directory left
    if mine:
        assert (out / 'keepdir' / 'thesis.tex').read_text() == 'keep\n'
    assert (out / 'report.md').read_text().startswith('# Mismatch report')
    report = _strict_json((out / 'report.json').read_text())
    assert [e['name'] for e in report['effects']] == ['first_order_lag']
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask  # not mkdtemp's 0700


def test_failed_run_leaves_an_existing_out_as_it_was(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'report.json').write_text('{"previous": true}')
    bad = tmp_path / 'bad.mcap'
    bad.write_text('not a bag\n')
    assert main(['mismatch', str(bad), '--out', str(out)]) == 2
    assert [p.name for p in out.iterdir()] == ['report.json']
    assert (out / 'report.json').read_text() == '{"previous": true}'


def test_out_that_is_a_file_fails_first_naming_it(lag_bag: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / 'thesis.tex'
    out.write_text('keep\n')
    assert main(['mismatch', str(lag_bag), '--out', str(out / 'report')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and 'not a directory' in err[0]
    assert '[mismatch] read' not in ''.join(err)  # before the bag was read
    assert out.read_text() == 'keep\n'


def test_report_json_is_strict_json(tmp_path: Path) -> None:
    result = analyse(scenario_recording(SCENARIOS['none'], 0, duration_s=5.0))
    result.report['fit']['gyro']['heldout_rmse_after'] = float('nan')  # e.g. no usable held-out sample
    result.report['located'].append({'channel': 'gyro', 't_start': 0.0, 't_end': 2.0, 'regime': 'bump',
                                     'statistic': math.inf, 'p_value': 0.0})
    write_report(result, tmp_path)
    report = _strict_json((tmp_path / 'report.json').read_text())
    assert report['fit']['gyro']['heldout_rmse_after'] is None
    assert report['located'][-1]['statistic'] is None


def test_stdout_is_strict_json(lag_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(['mismatch', str(lag_bag), '--out', str(tmp_path / 'out')]) == 0
    fit = _strict_json(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(fit) == {'linear', 'angular', 'gyro'}


@pytest.mark.parametrize('stamped_commands', [True, False])
def test_streams_on_two_clocks_are_an_error_naming_a_stamped_topic(tmp_path: Path, stamped_commands: bool) -> None:
    bag = _loop_like_bag(tmp_path / 'loop_bag', stamped_commands=stamped_commands)
    with pytest.raises(BagError) as err:
        load_recording(bag)
    message = str(err.value)
    assert message.startswith(f'{bag}: /cmd_vel has no header stamps') and 'another clock (sim time?)' in message
    assert '/odom, /imu' in message
    assert ('--cmd-topic (TwistStamped in this bag: /gpmpc/command)' in message) == stamped_commands
    assert ('no TwistStamped' in message) != stamped_commands


@pytest.mark.parametrize('topics, need_cmd', [(TopicNames(cmd='/gpmpc/command'), True),
                                              (TopicNames(), False),
                                              (TopicNames(cmd='/imu'), False)])  # not a Twist: not looked at
def test_stamped_or_no_commands_read_a_loop_bag_on_sim_time(tmp_path: Path, topics: TopicNames,
                                                            need_cmd: bool) -> None:
    recording = load_recording(_loop_like_bag(tmp_path / 'loop_bag'), topics, need_cmd=need_cmd)
    assert recording.duration == pytest.approx(5.0, abs=0.1)
    assert (recording.cmd is None) != need_cmd


def test_odometry_reference_on_a_loop_bag_ignores_the_command_topic(tmp_path: Path) -> None:
    bag = _loop_like_bag(tmp_path / 'loop_bag', duration_s=20.0)
    out = tmp_path / 'out'
    assert main(['mismatch', str(bag), '--reference', 'odom-yaw-rate', '--cmd-topic', '/imu', '--out', str(out)]) == 0
    report = _strict_json((out / 'report.json').read_text())
    assert report['duration_s'] == pytest.approx(20.0, abs=0.1)
    assert all(v is not None for v in report['fit']['gyro'].values())


@pytest.mark.parametrize('argv, named', [
    (['--demo', '--duration', '0'], '--duration: must be'),
    (['--demo', '--duration', '-5'], '--duration: must be'),
    (['--demo', '--duration', '2.5'], '--duration: must be'),
    (['--demo', '--duration', 'nan'], '--duration: must be'),
    (['--demo', '--seeds', '0'], '--seeds: must be >= 1'),
    (['--demo', '--dt', '0'], '--dt: must be a number in [0.0001, 0.1], got 0.0'),
    (['--demo', '--fit-fraction', '1'], '--fit-fraction: must be'),
    (['--demo', '--fit-fraction', '0'], '--fit-fraction: must be'),
    (['--demo', '--max-effects', '-1'], '--max-effects: must be an integer'),
    (['--demo', '--bic-threshold', '-1'], '--bic-threshold: must be'),
    (['BAG', '--demo'], 'give either a BAG or --demo'),
    (['BAG', '--dt', '-0.01'], '--dt: must be'),
    (['BAG', '--fit-fraction', 'nan'], '--fit-fraction: must be'),
    (['BAG', '--seeds', '0'], '--seeds 0: only for --demo'),
    (['BAG', '--duration', '5'], '--duration 5: only for --demo'),
    (['BAG', '--seeds', '3', '--duration', '20'], '--seeds 3 and --duration 20: only for --demo'),
])
def test_bad_arguments_are_one_line_and_no_output(lag_bag: Path, tmp_path: Path, argv: list[str], named: str,
                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / 'out'
    argv = [str(lag_bag) if a == 'BAG' else a for a in argv]
    assert main(['mismatch', *argv, '--out', str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and 'AnalysisOptions' not in err[0], err
    assert not out.exists()


def test_shortest_demo_runs_and_keeps_foreign_files(tmp_path: Path) -> None:
    out = tmp_path / 'demo'
    out.mkdir()
    (out / 'notes.txt').write_text('keep\n')
    assert main(['mismatch', '--demo', '--duration', '10', '--seeds', '1', '--fit-fraction', '0.2',
                 '--out', str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {'notes.txt', 'bags', 'reports', 'detection.json', 'detection.md'}
    table = _strict_json((out / 'detection.json').read_text())
    assert len(table['rows']) == len(SCENARIOS) and table['analysis_time_s']['recording_s'] == 10.0
    assert {p.name for p in (out / 'reports' / 'none').iterdir()} == REPORT


def _rewritten(source: Path, path: Path, change) -> Path:
    """A copy of bag `source` with each message passed through `change(topic, receive_ns, msg)` ->
    (receive_ns, msg)."""
    with BagWriter(path) as bag:
        for m in read_messages(source):
            receive, msg = change(m.topic, m.timestamp, m.msg)
            bag.write(m.topic, m.msgtype, receive, msg)
    return path


@pytest.mark.parametrize('lead_s, error', [(0.3, True), (0.05, True), (0.005, False), (-0.3, False)])
def test_sensor_stamps_after_their_receipt_beside_unstamped_commands_are_an_error(
        lag_bag: Path, tmp_path: Path, lead_s: float, error: bool) -> None:
    """Before, a sensor clock 0.3 s ahead of the recorder was named a 300 ms actuation delay."""
    def receive_early(topic: str, receive: int, msg: object) -> tuple[int, object]:
        return (receive - int(lead_s * 1e9), msg) if topic != '/cmd_vel' else (receive, msg)
    bag = _rewritten(lag_bag, tmp_path / 'clock', receive_early)
    if error:
        with pytest.raises(BagError, match=r'/odom, /imu carry header stamps [\d.]+ s \(median\) after they were '
                                           r"received: their clock runs ahead of the recorder's"):
            load_recording(bag)
        return
    warnings = load_recording(bag).warnings
    assert any('before their receive times' in w for w in warnings) == (lead_s < -0.1), warnings


def test_odometry_twist_in_the_odom_frame_is_a_warning(lag_bag: Path, tmp_path: Path) -> None:
    """Before, a world-frame twist was named a wheel scale error of 0.3 with no word on the frame."""
    heading = [0.0, None]  # [rad], last stamp [s]
    Vector3 = TYPESTORE.types['geometry_msgs/msg/Vector3']

    def to_world(topic: str, receive: int, msg: object) -> tuple[int, object]:
        if topic == '/odom':
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            heading[0] += msg.twist.twist.angular.z * (0.0 if heading[1] is None else t - heading[1])
            heading[1] = t
            v = msg.twist.twist.linear.x
            msg.twist.twist.linear = Vector3(x=v * math.cos(heading[0]), y=v * math.sin(heading[0]), z=0.0)
        return receive, msg
    recording = load_recording(_rewritten(lag_bag, tmp_path / 'world', to_world))
    assert any(w.startswith('/odom: twist.linear.y carries') and 'REP 105' in w for w in recording.warnings)
    assert not load_recording(lag_bag).warnings


def test_imu_samples_without_an_angular_velocity_are_left_out_and_counted(lag_bag: Path, tmp_path: Path) -> None:
    """angular_velocity_covariance[0] = -1 says the message has no angular velocity (sensor_msgs/Imu)."""
    marked = []

    def without_rate(topic: str, receive: int, msg: object) -> tuple[int, object]:
        if topic == '/imu' and len(marked) < 50:
            covariance = msg.angular_velocity_covariance.copy()  # read-only as deserialised
            covariance[0] = -1.0
            msg.angular_velocity_covariance = covariance
            msg.angular_velocity.z = 9.0  # what a driver may leave there
            marked.append(receive)
        return receive, msg
    clean, recording = load_recording(lag_bag), load_recording(_rewritten(lag_bag, tmp_path / 'norate', without_rate))
    assert len(recording.imu.t) == len(clean.imu.t) - 50 and np.all(recording.imu.values[:, 0] != 9.0)
    assert ('/imu: 50 messages with angular_velocity_covariance[0] = -1 (no angular velocity) left out'
            in recording.warnings)


def test_a_gyro_on_the_y_axis_is_named_and_read_with_imu_axis(lag_bag: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    Vector3 = TYPESTORE.types['geometry_msgs/msg/Vector3']

    def y_up(topic: str, receive: int, msg: object) -> tuple[int, object]:
        if topic == '/imu':
            msg.angular_velocity = Vector3(x=0.0, y=msg.angular_velocity.z, z=0.0)
        return receive, msg
    bag = _rewritten(lag_bag, tmp_path / 'y_up', y_up)
    assert main(['mismatch', str(bag), '--out', str(tmp_path / 'z')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if not line.startswith('[mismatch]')] == err[-1:]  # one error line, last
    assert 'the IMU is mounted with its y axis up, use --imu-axis y' in err[-1]
    out = tmp_path / 'y'
    assert main(['mismatch', str(bag), '--imu-axis', 'y', '--out', str(out)]) == 0
    report = _strict_json((out / 'report.json').read_text())
    assert [e['name'] for e in report['effects']] == ['first_order_lag']
    assert report['topics'] == {'cmd': '/cmd_vel', 'odom': '/odom', 'imu': '/imu', 'imu_axis': 'y'}


def test_the_topics_read_are_reported_and_a_fallback_is_a_warning(lag_bag: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / 'out'
    sim = tmp_path / 'sim.yaml'
    sim.write_text('angular:\n  delay_s: 0.02\n')
    assert main(['mismatch', str(lag_bag), '--odom-topic', '/nope', '--sim', str(sim), '--out', str(out)]) == 0
    report = _strict_json((out / 'report.json').read_text())
    assert report['topics'] == {'cmd': '/cmd_vel', 'odom': '/odom', 'imu': '/imu', 'imu_axis': 'z'}
    assert report['warnings'] == ['no odom topic /nope: read /odom, the only nav_msgs/msg/Odometry topic']
    assert report['sim'] == str(sim) and report['sim_changes'] == {'angular': {'delay_s': 0.02}}
    err = capsys.readouterr().err
    assert 'topics cmd /cmd_vel, odom /odom, imu /imu (gyro axis z)' in err and 'warning: no odom topic /nope' in err
    markdown = (out / 'report.md').read_text()
    assert f"Reference simulator: `{sim}` (angular {{'delay_s': 0.02}})" in markdown and '## Warnings' in markdown


def _copied(source: Path, path: Path, twice: tuple[str, ...]) -> Path:
    """A copy of bag `source` with every message of the topics `twice` recorded twice."""
    with BagWriter(path) as bag:
        for m in read_messages(source):
            for _ in range(2 if m.topic in twice else 1):
                bag.write(m.topic, m.msgtype, m.timestamp, m.msg)
    return path


@pytest.mark.parametrize('twice', [('/odom', '/imu'), ('/odom',), ('/cmd_vel', '/imu')])
def test_messages_recorded_twice_are_read_once_with_a_warning(tmp_path: Path, twice: tuple[str, ...]) -> None:
    """Before, the copies' zero differences halved the noise floor: an effect-free recording with /odom and
    /imu recorded twice was named bumps on both axes."""
    source = tmp_path / 'none'
    write_recording(source, scenario_recording(SCENARIOS['none'], 0, duration_s=20.0))
    original = load_recording(source)
    recording = load_recording(_copied(source, tmp_path / 'twice', twice))
    for name in ('cmd', 'odom', 'imu', 'gyro_axes'):
        np.testing.assert_array_equal(getattr(recording, name).t, getattr(original, name).t)
        np.testing.assert_array_equal(getattr(recording, name).values, getattr(original, name).values)
    counts = {topic: len(getattr(original, name)) for name, topic in original.topics.items()}
    assert recording.warnings == [f'{topic}: {counts[topic]} of its {2 * counts[topic]} messages repeat an earlier '
                                  'one (same stamp and values): each is read once'
                                  for topic in ('/cmd_vel', '/odom', '/imu') if topic in twice]
    report = analyse(recording).report
    assert not report['mismatch_found'] and report['effects'] == [], report['effects']


def _two_runs(source: Path, path: Path, back_s: float) -> Path:
    """Bag `source` recorded twice in a row: receive times go on, the second run's header stamps (commands
    as TwistStamped, stamped too) start `back_s` before the first run's last stamp."""
    T = TYPESTORE.types
    messages = list(read_messages(source))
    run_ns = max(m.timestamp for m in messages) - min(m.timestamp for m in messages)
    with BagWriter(path) as bag:
        for k in range(2):
            for m in messages:
                stamp_ns = m.timestamp + k * (run_ns - int(back_s * 1e9))
                stamp = T['builtin_interfaces/msg/Time'](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
                if m.topic == '/cmd_vel':
                    msg = T['geometry_msgs/msg/TwistStamped'](header=T['std_msgs/msg/Header'](stamp=stamp,
                                                                                             frame_id=''), twist=m.msg)
                    bag.write('/cmd', 'geometry_msgs/msg/TwistStamped', m.timestamp + k * (run_ns + 10**8), msg)
                    continue
                m.msg.header.stamp = stamp
                bag.write(m.topic, m.msgtype, m.timestamp + k * (run_ns + 10**8), m.msg)
    return path


@pytest.mark.parametrize('back_s, error', [(20.0, True), (2.0, True), (0.2, False)])
def test_header_stamps_that_restart_are_an_error_naming_the_topic_where_and_by_how_much(
        tmp_path: Path, back_s: float, error: bool) -> None:
    """Before, two effect-free runs in one bag were merged by stamp and named three effects (angular and
    linear scale errors of 0.52 and 0.63, a gyro bias); a small step back is put in stamp order."""
    source = tmp_path / 'none'
    write_recording(source, scenario_recording(SCENARIOS['none'], 0, duration_s=20.0))
    bag = _two_runs(source, tmp_path / 'two', back_s)
    topics = TopicNames(cmd='/cmd')
    if not error:
        assert load_recording(bag, topics).warnings == []
        return
    with pytest.raises(BagError) as err:
        load_recording(bag, topics)
    found = re.match(rf'{re.escape(str(bag))}: /(cmd|odom|imu): header stamps go back ([\d.]+) s at its message '
                     r'\d+, received 20\.\d\d s into the bag: two runs or a restarted clock in one bag', str(err.value))
    assert found and float(found[2]) == pytest.approx(back_s, abs=0.1), str(err.value)
    out = tmp_path / 'out'
    assert main(['mismatch', str(bag), '--cmd-topic', '/cmd', '--out', str(out)]) == 2
    assert not out.exists()


@pytest.mark.parametrize('world_frame', [False, True])
def test_the_odometry_frame_warning_is_worked_out_on_the_finite_samples(lag_bag: Path, tmp_path: Path,
                                                                       world_frame: bool) -> None:
    """Before, every fifth /odom linear.x NaN gave "twist.linear.y carries nan % of the speed"."""
    Vector3 = TYPESTORE.types['geometry_msgs/msg/Vector3']
    seen = [0]

    def damage(topic: str, receive: int, msg: object) -> tuple[int, object]:
        if topic == '/odom':
            seen[0] += 1
            v = msg.twist.twist.linear.x
            msg.twist.twist.linear = Vector3(x=math.nan if seen[0] % 5 == 0 else 0.6 * v,
                                             y=0.8 * v if world_frame else 0.0, z=0.0)
        return receive, msg
    warnings = load_recording(_rewritten(lag_bag, tmp_path / 'nan', damage)).warnings
    frame = [w for w in warnings if 'REP 105' in w]
    assert len(frame) == world_frame and not any('nan' in w for w in warnings), warnings
    assert all(w.startswith('/odom: twist.linear.y carries 80 % of the speed (RMS ') for w in frame), frame


def test_the_demo_prints_its_table_and_its_reports_name_the_bags_where_they_end_up(tmp_path: Path, capsys) -> None:
    """Before, the reports named the deleted staging directory's bags, and the command printed no table."""
    out = tmp_path / 'demo'
    assert main(['mismatch', '--demo', '--seeds', '1', '--duration', '10', '--out', str(out)]) == 0
    printed = capsys.readouterr().out
    assert '| scenario | hidden effect |' in printed and f'wrote {out}/detection.json' in printed
    reports = sorted((out / 'reports').glob('*/report.json'))
    assert len(reports) == 8
    for report_json in reports:
        report = _strict_json(report_json.read_text())
        assert Path(report['source']).is_dir() and Path(report['source']).parent == out / 'bags', report['source']
        assert (out / 'reports' / report_json.parent.name / 'report.md').read_text().startswith(
            f'# Mismatch report: {report["source"]}')


def test_sigterm_ends_a_run_as_ctrl_c_does_leaving_no_staging_directory(tmp_path):
    """Before, SIGTERM (a CI job's timeout) killed it with exit 143 and left DIR/.staging-* (19 MB) for good."""
    out = tmp_path / 'out'
    out.mkdir()
    run = subprocess.Popen([sys.executable, '-m', 'gpmpc_ros.cli', 'mismatch', '--demo', '--seeds', '1',
                            '--out', str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120.0
    while not list(out.glob('.staging-*')) and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(out.glob('.staging-*')), 'the run never staged its outputs'
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=120)
    # (a signal inside a numba compile adds llvmlite's "Exception ignored" lines at exit)
    assert run.returncode == 130 and 'gpmpc mismatch: interrupted' in err.splitlines(), err
    assert list(out.iterdir()) == []
