"""`gpmpc loop` ended early: Ctrl-C and SIGTERM (one, or a second while it stops) and a stalled node."""
import json
import signal
import struct
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

import gpmpc_ros.commands.loop as loop
from gpmpc_ros.io.bags import read_messages


@pytest.mark.parametrize('signals', [(signal.SIGINT,), (signal.SIGTERM,), (signal.SIGINT, signal.SIGTERM),
                                     (signal.SIGINT, signal.SIGINT)],
                         ids=['Ctrl-C', 'SIGTERM', 'Ctrl-C then SIGTERM', 'Ctrl-C twice'])
def test_an_interrupted_loop_exits_130_keeps_its_bag_and_says_so_in_its_summary(tmp_path, signals):
    """Before, one signal gave exit 0 or 1 and a summary like a finished run's; a second one 0.1 s later
    deleted the bag and aborted in C++ (exit 134)."""
    out, bag = tmp_path / 'out', tmp_path / 'run.mcap'
    run = subprocess.Popen([sys.executable, '-m', 'gpmpc_ros.cli', 'loop', '--duration', '1e5', '--record', str(bag),
                            '--out', str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in run.stdout:  # servoing: a progress line with its time
        if line.startswith('[loop] t='):
            break
    for sig in signals:
        run.send_signal(sig)
        time.sleep(0.1)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert err.strip().splitlines()[-1] == 'gpmpc loop: interrupted', err
    assert 'terminate' not in err and 'Traceback' not in err, err
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['ended'] == 'interrupted' and summary['requested_duration_s'] == 1e5
    assert summary['interrupted']['signal'] == signals[0].name
    assert summary['interrupted']['later_signals'] == len(signals) - 1
    assert summary['interrupted']['servo_s'] == summary['duration_s'] is not None
    assert any(m.topic == '/gpmpc/command' for m in read_messages(bag))


def test_a_stopped_node_ends_a_lock_step_loop_naming_it(tmp_path, monkeypatch):
    """Before, a SIGSTOPped node held the loop for 20 x its duration, then it was 'not converged'."""
    monkeypatch.setattr(loop, 'STALL_S', 3.0)

    stopped = []

    def stop_perception(nodes, recorder):  # once servoing
        if '/gpmpc/command' in recorder.latest and not stopped:
            nodes.running['perception_node'].send_signal(signal.SIGSTOP)
            stopped.append(True)
        return False

    result = loop.run_loop(duration_s=1e4, out=tmp_path, progress=False, hook=stop_perception)
    assert result.stalled == {**result.stalled, 'node': 'perception_node', 'topic': '/gpmpc/feature',
                              'process_state': 'stopped'}
    assert result.summary['ended'] == 'stalled' and result.summary['stalled'] == result.stalled
    assert result.died == []


def _header_cdr(stamp_ns: int) -> bytes:
    return b'\x00\x01\x00\x00' + struct.pack('<iI', stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


@pytest.mark.parametrize('after, stopped, stalled', [
    ({'sim_robot_node': 2, 'perception_node': 2, 'gyro_node': 2, 'controller_node': 2}, None, 'sim_robot_node'),
    ({'sim_robot_node': 3, 'perception_node': 1, 'gyro_node': 3, 'controller_node': 1}, None, 'perception_node'),
    ({'sim_robot_node': 3, 'perception_node': 3, 'gyro_node': 1, 'controller_node': 1}, None, 'gyro_node'),
    ({'sim_robot_node': 3, 'perception_node': 3, 'gyro_node': 3, 'controller_node': 1}, None, 'controller_node'),
    ({'sim_robot_node': 3, 'perception_node': 1, 'gyro_node': 3, 'controller_node': 1}, 'controller_node',
     'controller_node'),
], ids=['sim', 'perception', 'gyro', 'controller', 'a stopped process first'])
def test_the_stalled_node_is_the_first_whose_frames_fall_behind(monkeypatch, after, stopped, stalled):
    """The sim steps on without a command after its lockstep_timeout: the nodes after a stalled one advance."""
    monkeypatch.setattr(loop, '_process_state', lambda p: 'T' if p == stopped else 'S')
    nodes = SimpleNamespace(running={name: name for name in loop.NODES})
    before = {node: min(frame, 2) for node, frame in after.items()}
    recorder = SimpleNamespace(latest={})
    watch = loop.StallWatch()
    for now, frames in ((0.0, before), (loop.STALL_S - 0.1, after), (loop.STALL_S + 0.1, after)):
        recorder.latest = {loop.FRAME_OUTPUTS[node]: (0, _header_cdr(frame * 50_000_000))
                           for node, frame in frames.items()}
        report = watch.check(nodes, recorder, now, first_stamp=0.0)
        if now < loop.STALL_S:
            assert report is None
    assert report['node'] == stalled
    assert report['process_state'] == ('stopped' if stopped else 'S')


@pytest.mark.parametrize('result, code, line', [
    (loop.LoopResult(summary={'converged': True}, bag=None, died=['gyro_node']), 3, 'node(s) died: gyro_node'),
    (loop.LoopResult(summary={'converged': False}, bag=None, stalled={
        'node': 'gyro_node', 'topic': '/gpmpc/heading', 'servo_s': 1.5, 'process_state': 'stopped'}), 4,
     'gyro_node stalled: /gpmpc/heading has not advanced'),
    (loop.LoopResult(summary={'converged': False}, bag=None), 1, None),
], ids=['died', 'stalled', 'not converged'])
def test_the_exit_code_says_how_the_run_ended(tmp_path, monkeypatch, capsys, result, code, line):
    from gpmpc_ros.cli import main

    monkeypatch.setattr(loop, 'run_loop', lambda **kwargs: result)
    monkeypatch.setattr(signal, 'signal', lambda *args: None)  # not this process's SIGTERM (stop_on_sigterm)
    assert main(['loop', '--out', str(tmp_path)]) == code
    err = capsys.readouterr().err
    assert (line is None and err == '') or line in err, err
