"""HeadingIntegrator (`gpmpc_ros.robot.heading`): bias over the still period, integration by stamps, bad samples."""
from __future__ import annotations

import math

import pytest

from gpmpc_ros.io.messages import CLOCK_JUMP_NS, NS_PER_S, MessageError
from gpmpc_ros.robot.heading import MAX_STILL_RATE, HeadingIntegrator, StillPeriodError

DT = 0.01  # [s] a 100 Hz gyro
JUMP_S = CLOCK_JUMP_NS / NS_PER_S


def _feed(gyro: HeadingIntegrator, t0: float, rate: float, n: int) -> float | None:
    heading = None
    for k in range(n):
        heading = gyro.update(t0 + k * DT, rate)
    return heading


def test_the_still_period_s_mean_is_the_bias_and_is_taken_off_the_rate():
    gyro = HeadingIntegrator(initial_heading=0.5, bias_duration_s=1.0)
    assert _feed(gyro, 10.0, 0.01, 101) is None   # 1 s of samples: calibrated at the last, still no heading
    assert gyro.calibrated and gyro.bias == pytest.approx(0.01)
    heading = _feed(gyro, 11.0 + DT, 0.21, 100)                     # 0.2 rad/s net for 1 s
    assert heading == pytest.approx(0.5 + 0.2, abs=1e-9)


def test_no_heading_until_the_still_period_is_over():
    gyro = HeadingIntegrator(bias_duration_s=1.0)
    assert all(gyro.update(5.0 + k * DT, 0.0) is None for k in range(100))
    assert not gyro.calibrated


@pytest.mark.parametrize('t, rate, message', [
    (1.0, 0.0, 'is not after the previous one'),                   # a duplicate
    (0.5, 0.0, 'is not after the previous one'),                   # out of order
    (1.0 + DT, math.nan, 'beyond'),
    (1.0 + DT, 40.0, 'beyond'),
    (1.0 + DT, -math.inf, 'beyond'),
])
def test_a_bad_sample_is_refused_and_changes_nothing(t, rate, message):
    gyro = HeadingIntegrator(initial_heading=0.3)
    gyro.update(0.99, 0.0)
    assert gyro.update(1.0, 0.0) == pytest.approx(0.3)
    with pytest.raises(MessageError, match=message):
        gyro.update(t, rate)
    assert gyro.update(1.0 + 2 * DT, 1.0) == pytest.approx(0.3 + 2 * DT)   # held over the interval since 1.0


@pytest.mark.parametrize('direction', [1.0, -1.0])
def test_a_jumped_stamp_restarts_the_integration_there(direction):
    """One bogus stamp neither adds a long interval nor blocks every later sample."""
    gyro = HeadingIntegrator()
    gyro.update(100.0, 0.0)
    t = 100.0 + direction * (JUMP_S + 1.0)
    with pytest.raises(MessageError, match='stamp jumped'):
        gyro.update(t, 1.0)
    assert gyro.update(t + DT, 1.0) == pytest.approx(DT)


def test_a_jump_while_calibrating_restarts_the_still_period():
    gyro = HeadingIntegrator(bias_duration_s=1.0)
    _feed(gyro, 0.0, 0.5, 90)                   # 0.89 s of a wrong bias
    t = JUMP_S + 10.0
    with pytest.raises(MessageError, match='stamp jumped'):
        gyro.update(t, 0.02)
    _feed(gyro, t + DT, 0.02, 100)
    assert gyro.calibrated and gyro.bias == pytest.approx(0.02)


def test_reset_returns_to_the_initial_heading_and_keeps_the_bias():
    gyro = HeadingIntegrator(initial_heading=-0.2, bias_duration_s=0.5)
    _feed(gyro, 0.0, 0.01, 51)
    _feed(gyro, 0.51, 0.11, 50)
    gyro.reset()
    assert gyro.bias == pytest.approx(0.01)
    assert gyro.update(1.01 + DT, 0.01) == pytest.approx(-0.2)


@pytest.mark.parametrize('rates, mean, spread', [
    ([0.3], '0.3000', '0.0000'),            # turning at 0.3 rad/s all through the still period
    ([0.2, -0.2], '0.0020', '0.2000'),      # rocked to and fro: a plausible mean, an implausible spread
    ([-2 * MAX_STILL_RATE], '-0.1000', '0.0000'),
])
def test_a_still_period_that_shows_motion_is_refused_and_starts_again(rates, mean, spread):
    """Its mean was taken as the bias: a robot then standing still turned at -0.3 rad/s in the heading, unwarned."""
    gyro = HeadingIntegrator(initial_heading=0.1, bias_duration_s=1.0)
    for k in range(100):
        assert gyro.update(k * DT, rates[k % len(rates)]) is None
    with pytest.raises(StillPeriodError, match=rf'still period refused: its samples have mean {mean} rad/s and '
                                               rf'spread {spread} rad/s, beyond the 0.05 rad/s .* starts again'):
        gyro.update(1.0, rates[0])
    assert not gyro.calibrated
    assert _feed(gyro, 1.0 + DT, 0.01, 99) is None      # the new still period, from 1.0 s: 1 s of it at 2.0 s
    assert gyro.update(2.0, 0.01) is None and gyro.calibrated and gyro.bias == pytest.approx(0.01)
    assert gyro.update(2.0 + DT, 0.01) == pytest.approx(0.1)    # standing still: the heading stands too


def test_a_still_robot_s_bias_and_noise_pass():
    gyro = HeadingIntegrator(bias_duration_s=1.0)
    noise = 0.9 * MAX_STILL_RATE
    _feed(gyro, 0.0, 0.0, 1)
    for k in range(1, 101):
        gyro.update(k * DT, 0.01 + noise * (-1) ** k)
    assert gyro.calibrated and gyro.bias == pytest.approx(0.01, abs=noise / 100)


@pytest.mark.parametrize('options, name', [({'bias_duration_s': -1.0}, 'bias_duration_s'),
                                           ({'max_rate': 0.0}, 'max_rate'), ({'max_still_rate': 0.0}, 'max_still_rate')])
def test_bad_options_are_refused_by_name(options, name):
    with pytest.raises(ValueError, match=f'^{name} must be'):
        HeadingIntegrator(**options)
