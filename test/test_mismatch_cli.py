"""`gpmpc mismatch` end to end: MCAP bags written with rosbags, damaged bags, real recordings."""
import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from gpmpc_ros.analysis.recording import load_recording, write_recording
from gpmpc_ros.analysis.synthetic import scenario_recording, scenarios
from gpmpc_ros.cli import main
from gpmpc_ros.core.plant import PlantConfig

SCENARIOS = {s.name: s for s in scenarios()}
REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get('GPMPC_SHARED_DATA', REPO.parent / 'shared' / 'data')) / 'real_robots'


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
    assert {p.name for p in out.iterdir()} == {'report.json', 'report.md', 'corrected_sim.yaml', 'overlay.png',
                                               'residuals.png'}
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
