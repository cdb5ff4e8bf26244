"""gpmpc_ros.analysis.mismatch on commands stamped off any update grid: 30 Hz MPC timer jitter.

The recordings are made here, without the core plant: each command acts from its own stamp and a lag
is the exact continuous-time response, so the replay's timing alone decides what is found.
"""
import math

import numpy as np
import pytest

from gpmpc_ros.analysis.mismatch import analyse
from gpmpc_ros.analysis.recording import Recording, Stream
from gpmpc_ros.analysis.synthetic import servo_commands

DURATION = 40.0  # [s]
PERIOD = 1.0 / 30.0  # [s] command period of the MPC
NOISE = {'v': 0.01, 'w': 0.02, 'gyro': 0.01}  # [m/s, rad/s, rad/s] sensor noise stds


def true_velocity(t_cmd: np.ndarray, cmd: np.ndarray, t: np.ndarray, *, tau: float) -> np.ndarray:
    """Held command through a continuous first-order lag of `tau` [s] (none at 0), at times `t`."""
    state = np.zeros(len(t_cmd))  # lag state at each command stamp
    for k in range(1, len(t_cmd)):
        decay = math.exp(-(t_cmd[k] - t_cmd[k - 1]) / tau) if tau > 0.0 else 0.0
        state[k] = cmd[k - 1] + (state[k - 1] - cmd[k - 1]) * decay
    k = np.searchsorted(t_cmd, t, side='right') - 1  # the command in effect, -1 before the first
    j = np.maximum(k, 0)
    decay = np.exp(-(t - t_cmd[j]) / tau) if tau > 0.0 else np.zeros_like(t)
    return np.where(k >= 0, cmd[j] + (state[j] - cmd[j]) * decay, 0.0)


def recording(seed: int, *, jitter: float = 0.001, tau_w: float = 0.0, stamp_error: float = 0.0) -> Recording:
    """30 Hz servo commands stamped with timer jitter `jitter` [s] (std); 50 Hz odometry and 100 Hz
    gyro, noisy; the angular channel lags by `tau_w` [s]. The recorded command stamps are off the
    true ones by up to `stamp_error` [s] (not the motion)."""
    rng = np.random.default_rng(seed)
    t_cmd, cmd = servo_commands(DURATION, rng, T=PERIOD)
    t_cmd = np.maximum.accumulate(t_cmd + np.abs(rng.normal(0.0, jitter, len(t_cmd))))
    t_odom = np.arange(0.0, DURATION - 0.01, 0.02) + 0.0038
    t_imu = np.arange(0.0, DURATION - 0.01, 0.01) + 0.0014
    v = true_velocity(t_cmd, cmd[:, 0], t_odom, tau=0.0) + rng.normal(0.0, NOISE['v'], len(t_odom))
    w = true_velocity(t_cmd, cmd[:, 1], t_odom, tau=tau_w) + rng.normal(0.0, NOISE['w'], len(t_odom))
    gyro = true_velocity(t_cmd, cmd[:, 1], t_imu, tau=tau_w) + rng.normal(0.0, NOISE['gyro'], len(t_imu))
    stamps = t_cmd + rng.uniform(-stamp_error, stamp_error, len(t_cmd))
    return Recording(cmd=Stream(stamps, cmd), odom=Stream(t_odom, np.stack([v, w], axis=1)),
                     imu=Stream(t_imu, gyro[:, None]), source=f'timing/seed{seed}')


def named(report: dict) -> list[tuple[str, str]]:
    return [(e['name'], e['channel']) for e in report['effects'] if e['name'] != 'bumps']


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_effect_free_jittered_commands_are_no_mismatch(seed: int) -> None:
    report = analyse(recording(seed)).report
    assert not report['mismatch_found'], report['located']
    assert named(report) == []
    assert report['fit']['gyro']['rmse_before'] == pytest.approx(NOISE['gyro'], rel=0.15)


@pytest.mark.parametrize('seed, tau', [(3, 0.0), (4, 0.0), (3, 0.1)])
def test_stamps_a_rounding_apart_give_one_verdict(seed: int, tau: float) -> None:
    """Exact 30 Hz stamps, every third on a 10 ms grid, against the same stamps rounded off by up
    to 1e-7 s (receive time against a header stamp)."""
    reports = [analyse(recording(seed, jitter=0.0, tau_w=tau, stamp_error=error)).report for error in (0.0, 1e-7)]
    assert reports[0]['mismatch_found'] == reports[1]['mismatch_found'] == (tau > 0.0)
    assert named(reports[0]) == named(reports[1])
    assert len(reports[0]['located']) == len(reports[1]['located'])


@pytest.mark.parametrize('seed, tau', [(5, 0.1), (6, 0.15)])
def test_true_lag_alone_is_named_and_exact(seed: int, tau: float) -> None:
    report = analyse(recording(seed, tau_w=tau)).report
    assert named(report) == [('first_order_lag', 'angular')]
    assert report['effects'][0]['params']['time_constant_s'] == pytest.approx(tau, rel=0.03)
