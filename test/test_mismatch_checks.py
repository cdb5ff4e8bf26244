"""The analyser's checks: frames and units of the inputs, the residual's input cross-correlation, timing."""
import numpy as np
import pytest
from scipy import signal as sps_signal

from gpmpc_ros.analysis import stats
from gpmpc_ros.analysis.mismatch import AnalysisOptions, analyse
from gpmpc_ros.analysis.report import _markdown
from gpmpc_ros.analysis.synthetic import scenario_recording, scenarios, servo_commands

SCENARIOS = {s.name: s for s in scenarios()}


def _recording(seed: int = 11, duration_s: float = 20.0):
    recording = scenario_recording(SCENARIOS['none'], seed, duration_s=duration_s)
    recording.source = 'frames.mcap'
    return recording


@pytest.mark.parametrize('stream, named', [
    ('odom', r'frames\.mcap: the odometry yaw rate has the wrong sign: its correlation with the commanded yaw '
             r'rate is -[01]\.\d\d and with the gyro -[01]\.\d\d; the odometry publisher reports angular\.z '
             r'negated'),
    ('cmd', r'the odometry and the gyro both turn against the commands: the commanded angular\.z has the wrong sign'),
])
def test_a_yaw_rate_of_the_wrong_sign_is_an_error_naming_the_fix(stream: str, named: str) -> None:
    """Before, a negated odometry w gave "No candidate effect paid for itself" at 14 × its noise floor."""
    recording = _recording()
    getattr(recording, stream).values[:, 1] *= -1.0
    with pytest.raises(ValueError, match=named):
        analyse(recording)


@pytest.mark.parametrize('reference', ['commands', 'odom-yaw-rate'])
def test_a_gyro_in_degrees_per_second_is_an_error_naming_the_units(reference: str) -> None:
    """Before: "No candidate effect paid for itself", a gyro RMSE of 8.2 rad/s and exit code 0."""
    recording = _recording()
    recording.imu.values *= np.degrees(1.0)
    if reference == 'odom-yaw-rate':
        recording.cmd = None
    with pytest.raises(ValueError, match=r'frames\.mcap: the gyro \(IMU axis z\) reads 5\d\.\d × the (odometry|'
                                         r'commanded) yaw rate .*a gyro in deg/s reads 57\.3 × one in rad/s'):
        analyse(recording, options=AnalysisOptions(reference=reference))


@pytest.mark.parametrize('colour', [0.0, 0.8])
@pytest.mark.parametrize('rate', [False, True])
def test_input_cross_correlation_p_is_uniform_for_an_independent_residual(colour: float, rate: bool) -> None:
    """Before, white residuals independent of a servo command gave p < 0.01 in 19 % of draws (p < 1e-6 in
    11 %): the lagged correlations of a held command are nearly equal, not 41 independent ones."""
    rng = np.random.default_rng(0)
    t_out = np.arange(0.5, 40.0, 0.02)
    draws = 400
    p = np.empty(draws)
    for i in range(draws):
        t, cmd = servo_commands(40.0, np.random.default_rng(100 + i % 20))
        u = np.interp(t_out, t, cmd[:, 1])
        residual = sps_signal.lfilter([1.0], [1.0, -colour], rng.standard_normal(len(t_out)))
        p[i] = stats.cross_correlation(residual, np.gradient(u) if rate else u, max_lag=20)['p_value']
    # 400 draws at 1 %: 4 expected, 12 or more has probability < 1e-3
    assert np.count_nonzero(p < 0.01) < 12
    assert 0.4 < np.mean(p < 0.5) < 0.6


def test_input_cross_correlation_finds_a_residual_that_depends_on_the_input() -> None:
    rng = np.random.default_rng(1)
    t_out = np.arange(0.5, 40.0, 0.02)
    t, cmd = servo_commands(40.0, np.random.default_rng(1))
    u = np.interp(t_out, t, cmd[:, 1])
    residual = 0.05 * (np.roll(u, 3) - u) + 0.01 * rng.standard_normal(len(t_out))  # an unmodelled 60 ms delay
    result = stats.cross_correlation(residual, np.gradient(u), max_lag=20)
    # the residual follows the input's rate over the 3 samples of the delay, with the opposite sign
    assert result['p_value'] < 1e-6 and 0 <= result['lag_samples'] <= 3 and result['peak'] < 0.0


@pytest.mark.parametrize('lead', [0.0, 0.3])
def test_a_measurement_ahead_of_its_input_is_reported_as_a_timing_lead(lead: float) -> None:
    """The Husky's gyro leads its odometry by about 0.35 s, which no delay (≥ 0) expresses: before, it read as
    "located, not named" without a word about timing."""
    recording = _recording(duration_s=30.0)
    recording.cmd = None  # the odometry yaw rate drives the gyro, as on the real robots
    recording.imu.t = recording.imu.t - lead
    report = analyse(recording, options=AnalysisOptions(reference='odom-yaw-rate')).report
    found = report['diagnostics']['gyro']['timing_lead']
    if lead:
        assert found['lead_s'] == pytest.approx(lead, abs=0.03)
        assert found['rmse_best_shift'] < 0.5 * found['rmse_no_shift']
        assert '## Timing' in _markdown(report) and 'gyro** leads its input by 0.3' in _markdown(report)
    else:
        assert found['lead_s'] is None and '## Timing' not in _markdown(report)
