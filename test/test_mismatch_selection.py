"""The analyser's forward selection: effects that trade against each other, refused candidates, fast lags."""
import copy
import math

import numpy as np
import pytest

from gpmpc_ros.analysis.mismatch import analyse
from gpmpc_ros.analysis.synthetic import SENSORS, servo_commands, simulate_recording
from gpmpc_ros.core.plant import ActuatorConfig, PlantConfig, SensorConfig

DURATION = 40.0  # [s] the tester's bags


def _report(seed: int, *, linear: ActuatorConfig | None = None, angular: ActuatorConfig | None = None,
            sensors: SensorConfig | None = None) -> dict:
    """The analysis of a servo recording of the plant with these effects."""
    config = PlantConfig(linear=linear or ActuatorConfig(), angular=angular or ActuatorConfig(),
                         sensors=sensors or copy.deepcopy(SENSORS), seed=seed)
    t, cmd = servo_commands(DURATION, np.random.default_rng(1000 + seed))
    return analyse(simulate_recording(config, t, cmd)).report


def _named(report: dict) -> dict[tuple[str, str], dict]:
    return {(e['name'], e['channel']): e for e in report['effects'] if e['name'] != 'bumps'}


@pytest.mark.parametrize('channel, delay, tau, seed', [
    ('linear', 0.05, 0.08, 11), ('linear', 0.05, 0.08, 13), ('both', 0.04, 0.07, 21)])
def test_a_delay_with_a_lag_on_one_channel_is_named_as_both(channel: str, delay: float, tau: float,
                                                            seed: int) -> None:
    """Before, the lag alone was fitted first (τ = 124 ms for 50 + 80 ms) and an acceleration limit invented
    beside it, or the acceleration limit came first (1.02 m/s², "p = 2e-287") and the delay was missed."""
    actuator = ActuatorConfig(delay_s=delay, time_constant_s=tau)
    report = _report(seed, linear=actuator, angular=actuator if channel == 'both' else None)
    named = _named(report)
    assert set(named) == {('delay', channel), ('first_order_lag', channel)}
    assert math.isclose(named['delay', channel]['params']['seconds'], delay, rel_tol=0.1)
    assert math.isclose(named['first_order_lag', channel]['params']['time_constant_s'], tau, rel_tol=0.1)
    for effect in named.values():  # each member pays by itself, given the other
        assert effect['evidence']['delta_bic'] > 10.0


def test_a_refused_best_candidate_gives_way_to_the_next() -> None:
    """A gyro reading 0.4 × the yaw rate is best fitted by an angular scale that ruins odometry's w; before, the
    selection stopped there ("No candidate effect paid for itself") and never tried the gyro scale."""
    sensors = copy.deepcopy(SENSORS)
    sensors.gyro_scale = 0.4
    report = _report(11, sensors=sensors)
    named = _named(report)
    assert set(named) == {('gyro_scale', 'gyro')}
    effect = named['gyro_scale', 'gyro']
    assert effect['evidence']['at_search_bound'] == 'low'
    assert 'the fit sits at the low end of its search range' in effect['explanation']
    fit = report['fit']['gyro']
    assert fit['heldout_rmse_after'] < 0.3 * fit['heldout_rmse_before']


def test_a_lag_faster_than_dt_is_named_and_nothing_in_its_place() -> None:
    """The replay integrates a lag exactly between stamps: before, τ = 8 ms < --dt was refused as not
    identifiable and an angular acceleration limit of 31 rad/s² named instead."""
    report = _report(11, linear=ActuatorConfig(time_constant_s=0.008), angular=ActuatorConfig(time_constant_s=0.008))
    named = _named(report)
    assert set(named) == {('first_order_lag', 'both')}
    assert math.isclose(named['first_order_lag', 'both']['params']['time_constant_s'], 0.008, rel_tol=0.25)
