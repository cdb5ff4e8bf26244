"""`gpmpc stress` verdicts: an interrupted run, a node that died, faults not all made, a soak that measured nothing."""
import json
import signal
import subprocess
import sys

import pytest

from gpmpc_ros.io.bags import read_messages


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['Ctrl-C', 'SIGTERM'])
def test_an_interrupted_stress_run_exits_130_with_no_report_and_a_readable_bag(tmp_path, sig):
    """Before, Ctrl-C after 2 of 15 cuts gave exit 0, "ok": true and a cuts.json; SIGTERM killed it with a
    0-byte bag left."""
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'cuts.json').write_text('{"meets_target": true}')  # an earlier run's
    run = subprocess.Popen([sys.executable, '-m', 'gpmpc_ros.cli', 'stress', 'cuts', '--cuts', '5', '--out', str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in run.stderr:
        if line.startswith('[stress] cut 1/'):
            break
    run.send_signal(sig)
    stdout, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert err.strip().splitlines()[-1] == 'gpmpc stress: interrupted', err
    assert stdout == ''
    assert not (out / 'cuts.json').exists() and not (out / 'cuts.png').exists()
    summary = json.loads((out / 'cuts_loop' / 'summary.json').read_text())
    assert summary['interrupted']['signal'] == sig.name
    assert any(m.topic == '/cmd_vel' for m in read_messages(out / 'cuts_loop' / 'loop_bag'))


CUTS = {'meets_target': True, 'target_s': 0.25, 'per_stream': {'camera': {'resumed': 5, 'moving_at_cut': 5}},
        'all': {'n': 15}, 'cuts': [{}] * 15, 'cuts_planned': 15, 'complete': True, 'nodes_died': []}
SOAK = {'growth_ok': True, 'gp_size': {'bounded': True}, 'max_growth_mb': 0.5, 'wall_minutes': 3.0,
        'nodes_died': [], 'stalled': None}


@pytest.mark.parametrize('item, change, failed', [
    ('cuts', {}, []),
    ('cuts', {'nodes_died': ['perception_node'], 'cuts': [{}] * 2, 'complete': False},
     ['node(s) died: perception_node', '2 of the 15 cuts made']),
    ('soak', {}, []),
    ('soak', {'nodes_died': ['controller_node']}, ['node(s) died: controller_node']),
    ('soak', {'stalled': {'node': 'gyro_node', 'servo_s': 80.0}}, ['the loop stalled: gyro_node at 80.0 s']),
    ('soak', {'max_growth_mb': None, 'growth_ok': False},
     ['memory growth not measured: too few samples after the warm-up']),
], ids=['cuts met', 'cuts node died', 'soak met', 'soak node died', 'soak stalled', 'soak measured nothing'])
def test_an_item_whose_loop_lost_a_node_or_did_not_finish_fails(tmp_path, monkeypatch, capsys, item, change, failed):
    """Before, a perception_node SIGKILLed after 2 of 15 cuts still gave exit 0 and "ok": true."""
    from gpmpc_ros.cli import main
    from gpmpc_ros.stress import faults, soak

    monkeypatch.setattr(faults, 'run_faults', lambda **kw: {**CUTS, **change})
    monkeypatch.setattr(soak, 'run_soak', lambda **kw: {**SOAK, **change})
    monkeypatch.setattr(signal, 'signal', lambda *args: None)  # not this process's SIGTERM (stop_on_sigterm)
    assert main(['stress', item, '--out', str(tmp_path / 'out')]) == (1 if failed else 0)
    verdict = json.loads(capsys.readouterr().out)[item]
    assert verdict['ok'] == (not failed) and verdict.get('failed', []) == failed


def test_the_shortest_soak_allowed_takes_enough_samples_after_its_warm_up(tmp_path):
    """Samples come on sim time: before, on wall time, a 2.2-min soak took 5 after the warm-up, too few."""
    from types import SimpleNamespace

    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message

    from gpmpc_ros.stress import metrics
    from gpmpc_ros.stress.soak import WARMUP_S, SoakSampler, min_sim_minutes

    duration_s = 60.0 * min_sim_minutes()
    sampler = SoakSampler(duration_s=duration_s, samples_path=tmp_path / 'samples.jsonl')
    recorder = SimpleNamespace(latest={})
    feature = PointStamped()
    for k in range(int(duration_s / 0.4)):  # a hook call every 0.4 s of sim time, to the run's end
        feature.header.stamp.sec, feature.header.stamp.nanosec = divmod(k * 400_000_000, 1_000_000_000)
        recorder.latest['/gpmpc/feature'] = (0, serialize_message(feature))
        sampler(SimpleNamespace(running={}), recorder)
    after = [s for s in sampler.samples if s['sim_s'] >= WARMUP_S]
    assert len(after) >= metrics.MIN_GROWTH_SAMPLES, [s['sim_s'] for s in after]
