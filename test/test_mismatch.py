"""Concealed-effect detection by gpmpc_ros.analysis.mismatch on recordings from the core plant."""
import dataclasses

import numpy as np
import pytest

from gpmpc_ros.analysis import mismatch
from gpmpc_ros.analysis.effects import Effect, candidate_library, explain
from gpmpc_ros.analysis.mismatch import AnalysisOptions, analyse, build_channels, split_time
from gpmpc_ros.analysis.recording import Recording, Stream
from gpmpc_ros.analysis.synthetic import (Scenario, effect_to_noise, judge, scenario_recording, scenarios,
                                          servo_commands, simulate_recording)
from gpmpc_ros.core.plant import ActuatorConfig, PlantConfig

SCENARIOS = {s.name: s for s in scenarios()}
DURATION = 40.0  # [s] shorter than the demo's 60 s, to keep the file fast


@pytest.fixture(scope='module')
def outcomes() -> dict:
    """Analysis of every scenario for two seeds (seeds differ from the demo's first ones)."""
    out = {}
    for name, scenario in SCENARIOS.items():
        for seed in (11, 12):
            report = analyse(scenario_recording(scenario, seed, duration_s=DURATION)).report
            out[name, seed] = (report, judge(scenario, report))
    return out


@pytest.mark.parametrize('name', [n for n, s in SCENARIOS.items() if s.expected])
@pytest.mark.parametrize('seed', [11, 12])
def test_concealed_effect_named_fitted_and_validated(outcomes: dict, name: str, seed: int) -> None:
    report, verdict = outcomes[name, seed]
    assert verdict['names_ok'], verdict['found']
    assert verdict['params_ok'], verdict['found']
    assert verdict['heldout_improved'], report['fit']
    assert report['mismatch_found']


@pytest.mark.parametrize('name', ['none', 'none_bumpy'])
@pytest.mark.parametrize('seed', [11, 12])
def test_no_effect_no_false_alarm(outcomes: dict, name: str, seed: int) -> None:
    report, verdict = outcomes[name, seed]
    assert verdict['found'] == []
    for f in report['fit'].values():
        assert f['rmse_after'] == f['rmse_before']


def test_bumps_reported_not_modelled(outcomes: dict) -> None:
    report, _ = outcomes['none_bumpy', 11]
    bumps = [e for e in report['effects'] if e['name'] == 'bumps']
    assert bumps and all(len(e['params']['times']) >= 3 for e in bumps)
    # odometry's w and the gyro see the same bumps: each is listed once
    assert all(np.all(np.diff(e['params']['times']) > 0.015) for e in bumps)
    assert report['corrected_config']['bumps']['rate_hz'] == 0.0


def test_gyro_bias_is_below_the_noise_per_sample() -> None:
    scenario = SCENARIOS['gyro_bias']
    ratio = effect_to_noise(scenario, scenario_recording(scenario, 0, duration_s=10.0))
    assert ratio['gyro'] < 0.5 and ratio['linear'] == 0.0


def test_report_schema(outcomes: dict) -> None:
    report, _ = outcomes['pair', 11]
    assert set(report) >= {'mismatch_found', 'located', 'effects', 'fit', 'corrected_sim', 'dropped_samples', 'topics',
                           'warnings', 'sim', 'sim_changes'}
    assert report['sim'] is None and report['sim_changes'] == {} and report['warnings'] == []
    assert report['dropped_samples'] == {}
    for window in report['located']:
        assert set(window) == {'channel', 't_start', 't_end', 'regime', 'statistic', 'p_value'}
        assert window['t_start'] < window['t_end'] and 0.0 <= window['p_value'] < 0.01
    for effect in report['effects']:
        assert set(effect) == {'name', 'channel', 'params', 'explanation', 'evidence'}
        assert effect['explanation'].startswith(('The simulator leaves out', 'The recording has'))
        assert effect['name'] == 'bumps' or effect['evidence']['at_search_bound'] is None
    for channel in report['fit'].values():
        assert {'rmse_before', 'rmse_after', 'heldout_rmse_before', 'heldout_rmse_after'} <= set(channel)


def test_located_windows_fall_in_the_creeping_regime_for_a_deadband(outcomes: dict) -> None:
    report, _ = outcomes['deadband', 11]
    regimes = report['regimes']['linear']
    assert regimes['creeping']['p_value'] < 1e-6
    assert regimes['cruising']['rms_over_noise'] < regimes['creeping']['rms_over_noise']


def test_remaining_residual_is_white_after_the_correction(outcomes: dict) -> None:
    report, _ = outcomes['first_order_lag', 11]
    assert report['diagnostics']['linear']['ljung_box']['p_value'] > 1e-3


def test_sim_config_already_holding_the_effect_finds_nothing() -> None:
    scenario = SCENARIOS['first_order_lag']
    recording = scenario_recording(scenario, 11, duration_s=DURATION)
    base = scenario.config(0)
    base.sensors.odom_linear_noise_std = 0.0
    report = analyse(recording, base=base).report
    assert [e['name'] for e in report['effects'] if e['name'] != 'bumps'] == []


def test_odom_reference_needs_no_commands() -> None:
    # A clean odometry yaw rate: with odometry noise like the gyro's the smoothing of a short lag pays too.
    config = SCENARIOS['gyro_bias'].config(11)
    config.sensors.odom_angular_noise_std = 0.002
    recording = simulate_recording(config, *servo_commands(DURATION, np.random.default_rng(11)))
    recording.cmd = None
    report = analyse(recording, options=AnalysisOptions(reference='odom-yaw-rate')).report
    assert list(report['fit']) == ['gyro']
    bias = [e for e in report['effects'] if e['name'] == 'gyro_bias']
    assert bias and bias[0]['params']['bias'] == pytest.approx(0.004, rel=0.25)
    with pytest.raises(ValueError, match='no commanded velocities'):
        build_channels(recording, 'commands')


@pytest.mark.parametrize('field, value', [('reference', 'wheels'), ('dt', 0.0), ('fit_fraction', 1.0),
                                          ('max_effects', -1), ('max_effects', 2.5), ('max_effects', True),
                                          ('ljung_box_lags', 2.5), ('ljung_box_lags', '20'), ('dt', True),
                                          ('alpha', float('nan')), ('window_s', None)])
def test_bad_options_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        AnalysisOptions(**{field: value}).validate()


@pytest.mark.parametrize('field, value', [('max_effects', np.int64(2)), ('ljung_box_lags', 10), ('dt', 0.02),
                                          ('spike_sigma', 6), ('alpha', np.float64(0.05))])
def test_good_options_pass(field: str, value: object) -> None:
    AnalysisOptions(**{field: value}).validate()


@pytest.mark.parametrize('stream, row, column', [('odom', 100, 0), ('odom', 300, 1), ('cmd', 50, 1),
                                                 ('imu', 7, 'stamp')])
def test_non_finite_samples_are_dropped_and_counted(stream: str, row: int, column: object) -> None:
    recording = scenario_recording(SCENARIOS['first_order_lag'], 0, duration_s=20.0)
    data = getattr(recording, stream)
    if column == 'stamp':
        data.t[row] = np.nan
    else:
        data.values[row, column] = np.nan
    messages: list[str] = []
    report = analyse(recording, progress=messages.append).report
    assert [e['name'] for e in report['effects'] if e['name'] != 'bumps'] == ['first_order_lag']
    assert report['dropped_samples'] == {stream: 1}
    assert any(m.startswith(f'{stream}: dropped 1 of {len(data)} samples') for m in messages)


@pytest.mark.parametrize('change, match', [
    (lambda r: setattr(r, 'odom', Stream(r.odom.t, np.c_[r.odom.values, r.odom.values[:, 0]])),
     r'odom stream must have .* values of shape \(n, 2\), got \(\d+,\) and \(\d+, 3\)'),
    (lambda r: setattr(r, 'imu', Stream(r.imu.t, r.imu.values[:, 0])), r'imu stream .* \(n, 1\)'),
    (lambda r: setattr(r, 'cmd', Stream(r.cmd.t, r.cmd.values[:, :1])), r'cmd stream .* \(n, 2\)'),
    (lambda r: setattr(r, 'odom', Stream(r.odom.t[:, None], r.odom.values)), r'odom stream must have stamps'),
    (lambda r: r.cmd.values.fill(np.nan), r'cmd stream has 0 samples with finite stamp and values out of'),
    (lambda r: r.imu.t.fill(np.inf), r'imu stream has 0 samples'),
    (lambda r: r.odom.values[2:].fill(np.nan), r'too short to analyse: linear has 0 usable samples'),
], ids=['odom-width', 'imu-1d', 'cmd-width', 'odom-stamps-2d', 'cmd-all-nan', 'imu-all-inf', 'odom-mostly-nan'])
def test_a_malformed_stream_is_an_error_naming_it(change, match: str) -> None:
    recording = scenario_recording(SCENARIOS['first_order_lag'], 11, duration_s=3.0)
    recording.source = 'bad.mcap'
    change(recording)
    with pytest.raises(ValueError, match='bad\\.mcap: ' + match):
        analyse(recording)


@pytest.mark.parametrize('duration, fit_fraction', [(0.8, 0.7), (2.0, 0.2), (1.5, 0.9)])
def test_a_recording_too_short_for_either_part_is_an_error_naming_it(duration: float, fit_fraction: float) -> None:
    recording = scenario_recording(SCENARIOS['first_order_lag'], 11, duration_s=duration)
    recording.source = 'short.mcap'
    with pytest.raises(ValueError, match=r'short\.mcap: too short to analyse: .* usable samples'):
        analyse(recording, options=AnalysisOptions(fit_fraction=fit_fraction))


def mpc_like_commands(duration_s: float, *, servo_s: float, rate: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """[v, w] at the camera rate: a decaying approach whose turn rate chatters ±0.1 rad/s from frame
    to frame, as an MPC's does, then zero commands at the target until the end."""
    t = np.arange(0.0, duration_s, 1.0 / rate)
    approach = np.exp(-t / 4.0) * (t < servo_s)
    chatter = 0.1 * (-1.0) ** np.arange(len(t)) * (t < servo_s)
    return t, np.stack([0.15 * approach, 0.2 * np.sin(t) * approach + chatter], axis=1)


def test_a_lag_under_a_chattering_command_that_ends_at_rest_is_named() -> None:
    """Before, the lagged response to the chatter was flagged as hundreds of bumps and masked, and the
    time split held out only zero commands: the lag of a 30 s loop bag went unnamed."""
    lag = ActuatorConfig(time_constant_s=0.072)
    t, cmd = mpc_like_commands(30.0, servo_s=12.0)
    recording = simulate_recording(Scenario('lag', [], '', linear=lag, angular=lag).config(3), t, cmd)
    report = analyse(recording).report
    assert [e for e in report['effects'] if e['name'] == 'bumps'] == []
    named = [e for e in report['effects'] if e['name'] != 'bumps']
    assert [(e['name'], e['channel']) for e in named] == [('first_order_lag', 'both')]
    assert abs(named[0]['params']['time_constant_s'] - 0.072) < 0.25 * 0.072
    assert 0.5 < report['split_time_s'] < 12.0


@pytest.mark.parametrize('fraction', [0.2, 0.7, 0.9])
def test_the_split_falls_where_that_share_of_the_input_activity_is_over(fraction: float) -> None:
    t = np.linspace(0.0, 30.0, 901)
    busy = np.where(t < 10.0, np.sin(3.0 * t), 0.0)  # active for the first third only
    split = split_time({'linear': (t, busy), 'angular': (t, 0.5 * busy)}, fraction=fraction, duration=30.0)
    assert 0.0 < split < 10.0
    change = np.abs(np.diff(busy))
    assert abs(change[t[1:] <= split].sum() / change.sum() - fraction) < 0.01


def test_without_input_activity_the_split_is_that_share_of_the_time() -> None:
    t = np.linspace(0.0, 20.0, 401)
    assert split_time({'linear': (t, np.full_like(t, 0.1))}, fraction=0.7, duration=20.0) == 14.0


def _wrong_axis(recording: Recording, axis: str) -> Recording:
    """`recording` as read with --imu-axis z from an IMU whose yaw rate is on `axis` (others: gyro noise)."""
    rates = np.random.default_rng(5).normal(0.0, 0.01, (len(recording.imu), 3))
    rates[:, 'xyz'.index(axis[-1])] = -recording.imu.values[:, 0] if axis.startswith('-') else recording.imu.values[:, 0]
    return dataclasses.replace(recording, imu=Stream(recording.imu.t, rates[:, 2:]),
                               gyro_axes=Stream(recording.imu.t, rates))


@pytest.mark.parametrize('axis, reference, named', [
    ('y', 'commands', 'the IMU is mounted with its y axis up, use --imu-axis y'),
    ('-z', 'commands', 'the IMU is mounted upside down, use --imu-axis -z'),
    ('-z', 'odom-yaw-rate', 'the IMU is mounted upside down, use --imu-axis -z'),
    ('-x', 'commands', 'the IMU is mounted with its x axis down, use --imu-axis -x'),
])
def test_a_gyro_on_another_axis_is_an_error_naming_the_axis_that_fits(axis: str, reference: str, named: str) -> None:
    """Before, a y-up IMU gave four invented actuator effects and "the robot does not turn"; an upside-down
    one a gyro scale of 0.5, the search bound."""
    recording = _wrong_axis(scenario_recording(SCENARIOS['pair'], 11, duration_s=20.0), axis)
    recording.source = 'imu.mcap'
    if reference == 'odom-yaw-rate':
        recording.cmd = None
    with pytest.raises(ValueError, match=r'imu\.mcap: the gyro \(IMU axis z\) does not measure the yaw rate') as err:
        analyse(recording, options=AnalysisOptions(reference=reference))
    assert named in str(err.value)


def test_a_sign_flip_is_named_without_the_other_axes() -> None:
    recording = scenario_recording(SCENARIOS['pair'], 11, duration_s=20.0)
    recording.imu.values *= -1.0
    with pytest.raises(ValueError, match='upside down, use --imu-axis -z'):
        analyse(recording)


def test_a_gyro_that_follows_the_yaw_rate_loosely_is_analysed() -> None:
    """The Jackal's skid-steer odometry reports 6 × the gyro's yaw rate (correlation 0.53): a real mismatch."""
    recording = scenario_recording(SCENARIOS['none'], 11, duration_s=20.0)
    rng = np.random.default_rng(0)
    recording.imu.values[:] = 0.5 * recording.imu.values + rng.normal(0.0, 0.1, recording.imu.values.shape)
    assert analyse(recording).report['fit']['gyro']['heldout_rmse_after'] is not None


def test_no_correction_makes_a_channel_worse_or_explains_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the axis check off, a gyro read on the wrong axis used to be "corrected" by effects that fitted
    it and made odometry's held-out w 2.3 times worse, each explaining 0 %."""
    monkeypatch.setattr(mismatch, 'check_gyro_axis', lambda recording: None)
    recording = _wrong_axis(scenario_recording(SCENARIOS['pair'], 11, duration_s=DURATION), 'y')
    report = analyse(recording).report
    for name, f in report['fit'].items():
        assert f['heldout_rmse_after'] <= f['heldout_rmse_before'] * (1.0 + 1e-9), name
    for effect in report['effects']:
        if effect['name'] != 'bumps':
            share = effect['evidence']['heldout_explained_fraction']
            assert share is None or share >= mismatch.MIN_EXPLAINED, effect


@pytest.mark.parametrize('dt', [0.001, 0.01, 0.05, 0.1])
def test_a_dt_longer_than_the_command_period_drops_no_command(dt: float) -> None:
    """Each command acts from its own stamp: before, a --dt of 0.05 or 0.1 s skipped 30 Hz commands."""
    t, cmd = mpc_like_commands(12.0, servo_s=10.0)  # 30 Hz
    report = analyse(simulate_recording(SCENARIOS['none'].config(3), t, cmd), options=AnalysisOptions(dt=dt)).report
    assert [e for e in report['effects'] if e['name'] != 'bumps'] == []


def test_a_sim_holding_the_effect_with_another_value_is_told_what_it_should_be() -> None:
    scenario = SCENARIOS['first_order_lag']
    base = PlantConfig.ideal()
    base.linear.time_constant_s = 0.2
    report = analyse(scenario_recording(scenario, 11, duration_s=DURATION), base=base, base_source='lag.yaml').report
    lag = [e for e in report['effects'] if e['name'] == 'first_order_lag']
    assert lag and lag[0]['explanation'].startswith(
        "The simulator's first-order lag between commanded and actual linear velocity, τ = 200 ms, should be τ = ")
    assert report['sim'] == 'lag.yaml' and report['sim_changes'] == {'linear': {'time_constant_s': 0.2}}


@pytest.mark.parametrize('value, bound', [(0.5, 'low'), (1.5, 'high'), (1.05, None)])
def test_a_fit_at_its_search_bound_says_so(value: float, bound: str | None) -> None:
    library = candidate_library(max_command={'linear': 0.5, 'angular': 1.0}, dt=0.01, reference_is_odometry=False)
    effect = Effect(next(c for c in library if c.name == 'gyro_scale'), value)
    assert effect.at_bound == bound
    text = explain(effect, explained_fraction=0.4, T=0.05)
    assert (f'at the {bound} end of its search range ({value:.3f})' in text) == (bound is not None)
