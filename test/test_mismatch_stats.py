"""Residual statistics, effect library and nominal correction of gpmpc_ros.analysis."""
import math

import numpy as np
import pytest

from gpmpc_ros.analysis import stats
from gpmpc_ros.analysis.correction import corrected_step, nominal_correction
from gpmpc_ros.analysis.effects import Candidate, Effect, apply_effects, explain
from gpmpc_ros.core.nominal import nominal_step
from gpmpc_ros.core.plant import ActuatorConfig, Plant, PlantConfig


@pytest.mark.parametrize('sigma', [0.001, 0.05])
def test_noise_floor_recovers_white_noise_under_a_piecewise_signal(sigma: float) -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 20, 2000)
    signal = np.where(t % 4 < 2, 0.3, -0.1) + 0.05 * np.sin(t)
    assert stats.noise_floor(signal + sigma * rng.standard_normal(t.size)) == pytest.approx(sigma, rel=0.1)


def test_ljung_box_accepts_white_and_rejects_correlated() -> None:
    rng = np.random.default_rng(1)
    white = rng.standard_normal(2000)
    correlated = np.convolve(white, np.ones(5) / 5, mode='same')
    assert stats.ljung_box(white, lags=20, fitted_params=1)['p_value'] > 0.01
    assert stats.ljung_box(correlated, lags=20, fitted_params=1)['p_value'] < 1e-6
    assert stats.ljung_box(white, lags=20, fitted_params=3)['dof'] == 17


def test_cross_correlation_finds_the_lag() -> None:
    rng = np.random.default_rng(2)
    x = rng.standard_normal(1000)
    result = stats.cross_correlation(np.roll(x, 3), x, max_lag=10)
    assert result['lag_samples'] == 3 and result['max_abs'] > 0.9 and result['p_value'] < 1e-9
    assert stats.cross_correlation(rng.standard_normal(1000), x, max_lag=10)['p_value'] > 1e-3


@pytest.mark.parametrize('rho, expected', [(0.0, 1.0), (0.5, 1 / 3)])
def test_white_weight_counts_independent_samples(rho: float, expected: float) -> None:
    rng = np.random.default_rng(3)
    x = np.zeros(20000)
    for i in range(1, x.size):
        x[i] = rho * x[i - 1] + rng.standard_normal()
    assert stats.white_weight(x) == pytest.approx(expected, abs=0.03)


def test_apply_effects_sets_both_channels_and_gyro() -> None:
    delay = Candidate('delay', 'both', 'seconds', 0.0, 0.5, step=0.01)
    bias = Candidate('gyro_bias', 'gyro', 'bias', -0.1, 0.1)
    config = apply_effects(PlantConfig.ideal(), [Effect(delay, 0.12), Effect(bias, 0.003)])
    assert config.linear.delay_s == config.angular.delay_s == 0.12
    assert config.sensors.gyro_bias == 0.003
    assert PlantConfig.ideal().linear.delay_s == 0.0  # the base is not modified
    assert delay.conflicts(Candidate('delay', 'linear', 'seconds', 0.0, 0.5))
    assert not delay.conflicts(bias)


def test_explanation_of_the_eq64_lag() -> None:
    lag = Effect(Candidate('first_order_lag', 'linear', 'time_constant_s', 0.004, 1.0), 0.05 / math.log(2))
    text = explain(lag, explained_fraction=0.86, T=0.05)
    assert text == ('The simulator leaves out a first-order lag between commanded and actual linear velocity: '
                    'τ = 72 ms (a = 0.50 per 50 ms step); it explains 86 % of the held-out linear velocity '
                    'residual above the noise floor.')


def test_nominal_correction_predicts_the_table1_plant() -> None:
    config = PlantConfig.table1()
    correction = nominal_correction(config, T=config.T)
    assert correction.lag_gain == pytest.approx((0.5, 0.5)) and correction.needs == []
    plant = Plant(config, np.array([0.5, 0.1, 0.0, 0.0, 0.0]))
    o = plant.true_observation()
    err_nominal, err_corrected = [], []
    for u in np.random.default_rng(4).uniform(-0.3, 0.3, (40, 2)):
        nxt = plant.step(u)
        err_nominal.append(np.abs(nominal_step(o, u, config.T, config.y_c) - nxt).max())
        err_corrected.append(np.abs(corrected_step(o, u, correction, T=config.T, y_c=config.y_c) - nxt).max())
        o = nxt
    assert max(err_corrected) < 0.1 * max(err_nominal)


def test_nominal_correction_lists_what_it_cannot_carry() -> None:
    config = PlantConfig(linear=ActuatorConfig(delay_s=0.1, deadband=0.01))
    needs = nominal_correction(config, T=0.05).needs
    assert any('delay' in n and '2 inputs' in n for n in needs) and any('deadband' in n for n in needs)


@pytest.mark.parametrize('values, quantiles, empty, expected', [
    ([], (50, 95, 99), None, {'n': 0, 'p50': None, 'p95': None, 'p99': None, 'max': None}),
    ([], (50,), float('nan'), {'n': 0, 'p50': float('nan'), 'max': float('nan')}),
    ([4.0], (50, 95), None, {'n': 1, 'p50': 4.0, 'p95': 4.0, 'max': 4.0}),
    (np.arange(1.0, 102.0), (50, 95, 99), None, {'n': 101, 'p50': 51.0, 'p95': 96.0, 'p99': 100.0, 'max': 101.0}),
    ((v for v in (3.0, 1.0, 2.0)), (50, 97.5), None, {'n': 3, 'p50': 2.0, 'p97.5': 2.95, 'max': 3.0}),
])
def test_percentiles_name_each_quantile_and_fill_empty_input(values, quantiles, empty, expected):
    got = stats.percentiles(values, quantiles=quantiles, empty=empty)
    assert list(got) == list(expected)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, nan_ok=True) if value is not None else got[key] is None
