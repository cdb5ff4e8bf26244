"""gpmpc stress without the loop: the figures' arithmetic, the sim's mute and task restarts, the namespaces."""
import os
import re
import shutil
import subprocess
import sys
from functools import partial

import numpy as np
import pytest

from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.robot.sim import SimRobot
from gpmpc_ros.stress import metrics
from gpmpc_ros.stress.faults import run_faults
from gpmpc_ros.stress.soak import run_soak, summarise_soak, task_outcomes
from gpmpc_ros.stress.two_hosts import run_two_hosts


def test_stop_latency_from_last_input_to_first_zero():
    cmd_t = np.arange(0.0, 2.0, 0.1)
    cmd = np.ones((cmd_t.size, 2))
    cmd[cmd_t > 1.25] = 0.0  # stops at 1.3
    r = metrics.stop_latency(input_t=np.arange(0.0, 1.05, 0.05), cut_t=1.6, cmd_t=cmd_t, cmd=cmd)
    assert r['moving'] and r['last_input_t'] == pytest.approx(1.0) and r['latency_s'] == pytest.approx(0.3)
    assert metrics.resumed(cmd_t=cmd_t, cmd=cmd, start_t=0.5, end_t=1.0)
    assert not metrics.resumed(cmd_t=cmd_t, cmd=cmd, start_t=1.3, end_t=2.0)
    at_rest = metrics.stop_latency(input_t=np.array([0.5]), cut_t=1.0, cmd_t=cmd_t, cmd=np.zeros_like(cmd))
    assert not at_rest['moving']  # a stop that was already there is not the cut's


def test_settle_time_and_memory_growth():
    t = np.linspace(0.0, 10.0, 101)
    speed = np.where(t < 3.0, 2.0, 0.5)
    assert metrics.settle_time(t=t, speed=speed, start_t=1.0, threshold=1.0) == pytest.approx(3.0)
    assert metrics.settle_time(t=t, speed=np.full_like(t, 2.0), start_t=1.0, threshold=1.0) is None
    flat = metrics.memory_growth(t=t, rss_mb=np.where(t < 2.0, 50.0 * t, 100.0), warmup_t=2.0)
    assert flat['growth_mb'] == pytest.approx(0.0) and flat['start_mb'] == pytest.approx(100.0)
    leak = metrics.memory_growth(t=t, rss_mb=100.0 + t, warmup_t=2.0)
    assert leak['growth_mb'] > 5.0 and leak['slope_mb_per_h'] == pytest.approx(3600.0)
    assert metrics.bounded(np.r_[np.arange(10), np.full(10, 9)])['bounded']
    assert not metrics.bounded(np.arange(20))['bounded']


def test_soak_summary_and_tasks():
    samples = [{'sim_s': 10.0 * i, 'rss_mb': {'a': 100.0 + (i < 3) * 20.0, 'b': 50.0 + 0.5 * i},
                'gp_size': min(20 * i, 200)} for i in range(40)]
    s = summarise_soak(samples, warmup_s=30.0)
    assert s['memory']['a']['growth_mb'] == pytest.approx(0.0)
    assert s['max_growth_mb'] == pytest.approx(s['memory']['b']['growth_mb']) and not s['growth_ok']
    assert s['gp_size']['bounded'] and s['gp_size_max'] == 200
    t = np.arange(0.0, 25.0, 1.0)
    state = np.where((t % 10 > 7)[:, None], 0.0, 1.0) * np.ones((t.size, 3))
    assert task_outcomes(feature_t=t, state=state, task_period_s=10.0, reached=lambda o: o[0] == 0.0) == [True, True]


def test_sim_restart_keeps_heading_and_places_the_robot():
    sim = SimRobot(PlantConfig.ideal(), np.array([0.5, 0.07, -0.5, 0.0, 0.0]), tag_size=0.16, tag_id=0,
                   intrinsics=(607.5, 606.2, 325.5, 243.8))
    sim.step(np.array([0.1, 0.2]), 0.5)
    yaw = sim.plant.pose[2]
    sim.restart(np.array([0.3, 0.08, yaw, 0.0, 0.0]), seed_offset=1)
    np.testing.assert_allclose(sim.plant.true_observation(), [0.3, 0.08, yaw, 0.0, 0.0], atol=1e-9)
    assert sim.image().max() > 0  # the tag moved with the task


def test_sim_mute_and_task_period_are_settable_at_run_time_and_checked():
    import rclpy
    from rclpy.parameter import Parameter

    from gpmpc_ros.nodes.sim_robot_node import SimRobotNode

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = SimRobotNode(context=context)
        images = []
        node._image_pub.publish = images.append
        node._publish_frame()
        assert node.set_parameters([Parameter('mute', value='camera, odom')])[0].successful
        node._publish_frame()
        assert len(images) == 1
        assert not node.set_parameters([Parameter('mute', value='lidar')])[0].successful
        assert node.set_parameters([Parameter('mute', value='')])[0].successful
        node._publish_frame()
        assert len(images) == 2
        assert node.set_parameters([Parameter('task_period', value=15.0)])[0].successful
        assert node._task_period_ns == 15_000_000_000
        assert not node.set_parameters([Parameter('task_period', value=-1.0)])[0].successful  # range
        assert node._task_period_ns == 15_000_000_000
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which('ip') is None, reason='needs root and iproute2')
def test_namespaces_joined_by_veth_and_always_removed():
    from gpmpc_ros.stress import two_hosts as th

    server = (f"import socket; s = socket.create_server(('{th.OFFBOARD_IP}', 7411)); s.settimeout(10); "
              "c, _ = s.accept(); c.sendall(c.recv(4))")
    client = ("import socket, time\nfor _ in range(50):\n  try:\n"
              f"    c = socket.create_connection(('{th.OFFBOARD_IP}', 7411), timeout=2); break\n"
              "  except OSError: time.sleep(0.1)\nc.sendall(b'ping'); print(c.recv(4).decode())")
    try:
        th.create_namespaces()
        echo = subprocess.Popen(['ip', 'netns', 'exec', th.OFFBOARD_NS, sys.executable, '-c', server])
        reply = subprocess.run(['ip', 'netns', 'exec', th.ROBOT_NS, sys.executable, '-c', client],
                               capture_output=True, text=True, timeout=20)
        echo.wait(timeout=10)
        assert reply.stdout.strip() == 'ping', reply.stderr
    finally:
        th.delete_namespaces()
    names = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert th.ROBOT_NS not in names and th.OFFBOARD_NS not in names


def test_cli_items_default_to_all_and_are_checked():
    from gpmpc_ros.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(['stress']).items == []
    assert parser.parse_args(['stress', 'cuts', 'two-hosts']).items == ['cuts', 'two-hosts']
    with pytest.raises(SystemExit):
        parser.parse_args(['stress', 'lidar'])


class _Clock:
    """Stands in for `time` in gpmpc_ros.stress.faults: wall and monotonic time advance only by sleep()."""

    def __init__(self) -> None:
        self.t = 1000.0

    def time(self) -> float:
        return self.t

    monotonic = time

    def sleep(self, s: float) -> None:
        self.t += s


class _Nodes:
    def __init__(self) -> None:
        self.calls = []

    def kill(self, name, sig):
        self.calls.append(('kill', name, sig))

    def start(self, name, *, parameters=None):
        self.calls.append(('start', name, parameters))


class _Recorder:
    def __init__(self) -> None:
        self.latest = {}

    def command(self, t: float, v: float) -> None:
        from geometry_msgs.msg import Twist
        from rclpy.serialization import serialize_message

        msg = Twist()
        msg.linear.x = v
        self.latest['/cmd_vel'] = (int(t * 1e9), serialize_message(msg))


def test_a_restart_that_brings_no_command_back_is_repeated_once(monkeypatch, tmp_path):
    import signal

    from gpmpc_ros.stress import faults

    clock, nodes, recorder = _Clock(), _Nodes(), _Recorder()
    monkeypatch.setattr(faults, 'time', clock)
    schedule = faults.KillSchedule(gp_file=tmp_path / 'gp.npz', config=None, kills=('perception_node',))
    recorder.command(clock.t, 0.1)
    assert schedule(nodes, recorder) is False  # servoing: armed, first fault settle_s later
    clock.sleep(schedule.settle_s + 0.1)
    schedule(nodes, recorder)
    assert nodes.calls == [('kill', 'perception_node', signal.SIGKILL), ('start', 'perception_node', {})]
    restart_t = schedule.events[0]['restart_t']
    clock.sleep(faults.RESTART_RETRY_S - 1.0)
    schedule(nodes, recorder)
    assert len(nodes.calls) == 2  # not yet
    clock.sleep(2.0)
    schedule(nodes, recorder)
    assert nodes.calls[2:] == [('kill', 'perception_node', signal.SIGINT), ('start', 'perception_node', {})]
    retry = schedule.events[0]['retry']
    assert retry['received']['/cmd_vel'] is None and retry['received']['/gpmpc/feature'] is None
    clock.sleep(1.0)
    schedule(nodes, recorder)
    assert len(nodes.calls) == 4  # retried once only
    recorder.command(clock.t - 0.05, 0.1)  # the retried node brings commands back
    schedule(nodes, recorder)
    assert schedule.events[0]['resumed_after_s'] == pytest.approx(clock.t - restart_t)
    assert schedule._pending is None


@pytest.mark.parametrize('args, error', [
    (['cuts', '--cuts', '-3'], '--cuts: must be >= 1, got -3'),
    (['cuts', '--cuts', '0'], '--cuts: must be >= 1, got 0'),
    (['cuts', '--timeout', '0'], '--timeout: must be >= 0.01 and <= 5, got 0.0'),
    (['cuts', '--timeout', '10'], '--timeout: must be >= 0.01 and <= 5, got 10.0'),  # the controller's range
    (['kills', '--timeout', '0.005'], '--timeout: must be >= 0.01 and <= 5, got 0.005'),
    (['soak', '--soak-minutes', '0'], '--soak-minutes: must be >= 2.5, got 0.0'),
    (['soak', '--soak-minutes', '2'], '--soak-minutes: must be >= 2.5, got 2.0'),  # all warm-up
    (['soak', '--soak-minutes', '2.2'], '--soak-minutes: must be >= 2.5, got 2.2'),  # 5 samples after it
    (['soak', '--task-period', '-1'], '--task-period: must be > 0, got -1.0'),
    (['two-hosts', '--duration', '0'], '--duration: must be > 0, got 0.0'),
    (['two-hosts', '--duration', 'inf'], '--duration: must be a finite number > 0, got inf'),
    (['cuts', '--domain-id', '233'], '--domain-id: must be >= 0 and <= 232, got 233'),
])
def test_cli_numeric_options_are_checked_before_anything_runs(tmp_path, capsys, args, error):
    from gpmpc_ros.cli import main

    assert main(['stress', *args, '--out', str(tmp_path / 'out')]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f'gpmpc stress: error: {error}']
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('run, error', [
    (partial(run_faults, item='cuts', cuts=-3), 'cuts: must be >= 1, got -3'),
    (partial(run_faults, item='lidar'), "item: must be 'cuts' or 'kills', got 'lidar'"),
    (partial(run_soak, sim_minutes=0.0), 'sim_minutes: must be >= 2.5 (warm-up 120 s, then 6 samples 5 s apart), '
                                         'got 0.0'),
    (partial(run_faults, item='cuts', timeout_s=10.0), 'timeout_s: must be >= 0.01 and <= 5, got 10.0'),
    (partial(run_two_hosts, duration_s=0.0), 'duration_s: must be > 0, got 0.0'),
], ids=['cuts', 'item', 'soak', 'timeout', 'two-hosts'])
def test_stress_runs_refuse_what_would_measure_nothing_before_starting(tmp_path, run, error):
    with pytest.raises(ValueError, match=re.escape(error)):
        run(out=tmp_path / 'out')
    assert not (tmp_path / 'out').exists()


def test_the_cuts_json_is_strict_when_a_figure_is_nan(tmp_path, monkeypatch):
    """A cut with no input before it has a NaN last input time: null in cuts.json, not a bare NaN."""
    import json

    from gpmpc_ros.commands import loop
    from gpmpc_ros.stress import faults

    monkeypatch.setattr(loop, 'run_loop', lambda **kwargs: loop.LoopResult(summary={}, bag=tmp_path / 'bag'))
    monkeypatch.setattr(faults, 'judge_cuts', lambda bag, events, on_s: {
        'cuts': [], 'per_stream': {}, 'all': metrics.latency_stats([]), 'meets_target': False,
        'first_cut': {'last_input_t': float('nan'), 'latency_s': np.float64(0.17)}})
    faults.run_faults(out=tmp_path / 'out', item='cuts', cuts=1)
    text = (tmp_path / 'out' / 'cuts.json').read_text()
    report = json.loads(text, parse_constant=lambda name: pytest.fail(f'non-standard literal {name}'))
    assert report['first_cut'] == {'last_input_t': None, 'latency_s': 0.17}


def test_the_cli_puts_the_loops_on_the_domain_given(tmp_path, monkeypatch, capsys):
    """Before, every item's loop took a domain from its pid: a CI job given a domain range could not keep it."""
    from gpmpc_ros.cli import main
    from gpmpc_ros.stress import faults, soak

    seen = {}
    monkeypatch.setattr(faults, 'run_faults', lambda **kw: seen.setdefault(kw['item'], kw) and {
        'meets_target': True, 'per_stream': {}, 'all': {}, 'all_resumed': True, 'converged_after_faults': True,
        'gp_size': 0, 'complete': True, 'nodes_died': [], 'cuts': [], 'cuts_planned': 0, 'target_s': 0.25})
    monkeypatch.setattr(soak, 'run_soak', lambda **kw: seen.setdefault('soak', kw) and {
        'growth_ok': True, 'gp_size': {'bounded': True}, 'max_growth_mb': 0.0, 'wall_minutes': 0.0,
        'nodes_died': [], 'stalled': None})
    assert main(['stress', 'cuts', 'kills', 'soak', '--domain-id', '77', '--out', str(tmp_path / 'out')]) == 0
    assert {item: kw['domain_id'] for item, kw in seen.items()} == {'cuts': 77, 'kills': 77, 'soak': 77}


@pytest.mark.parametrize('gp_checks', [True, False])
def test_kills_restart_the_controller_with_its_gp_file_only_when_it_has_a_gp(tmp_path, gp_checks):
    """T-MPC (kind tmpc) has no GP: its controller refuses a gp_file, so the kills leave those restarts out."""
    from gpmpc_ros.stress import faults

    schedule = faults.KillSchedule(gp_file=tmp_path / 'gp.npz', config=None, kills=('gyro_node',), gp_checks=gp_checks)
    gp_restarts = [step for step in schedule._plan if step[0] == 'gp']
    assert gp_restarts == ([('gp', str(tmp_path / 'gp.npz')), ('gp', '')] if gp_checks else [])
