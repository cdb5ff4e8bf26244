"""Tests of gpmpc_ros.core.plant: eq. (64), each actuator effect, kinematics, sensors, config."""
import copy
import math

import numpy as np
import pytest
import yaml

from gpmpc_ros.core.camera import interaction_matrix
from gpmpc_ros.core.plant import (ActuatorConfig, BumpConfig, Plant, PlantConfig, SensorConfig,
                                  actuator_response, lag_gain, lag_time_constant)

O0 = np.array([0.5, 0.1, 0.0, 0.0, 0.0])


def step_response(channel: ActuatorConfig, *, amplitude: float = 1.0, dt: float = 0.001,
                  t_end: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Actual velocity on a fine grid for a command step of `amplitude` at t = 0.1 s."""
    t_out = np.arange(1, int(round(t_end / dt)) + 1) * dt
    return t_out, actuator_response(np.array([0.0, 0.1]), np.array([0.0, amplitude]), t_out, channel, dt=dt)


def test_eq64_exact_at_dt_T() -> None:
    plant = Plant(PlantConfig.table1(), O0)
    rng = np.random.default_rng(1)
    v_prev = np.zeros(2)
    for _ in range(50):
        u = rng.uniform(-1.0, 1.0, 2)
        o = plant.step(u)
        v_prev = v_prev + 0.5 * (u - v_prev)  # eq. (64)
        np.testing.assert_allclose(o[3:], v_prev, rtol=0, atol=1e-14)


def test_table1_lag_gain_is_half() -> None:
    assert lag_time_constant(0.5, 0.05) == pytest.approx(0.05 / math.log(2.0))
    assert lag_gain(PlantConfig.table1().linear.time_constant_s, 0.05) == pytest.approx(0.5, abs=1e-15)
    assert lag_gain(0.0, 0.05) == 1.0 and lag_gain(lag_time_constant(0.2, 0.1), 0.1) == pytest.approx(0.2)


@pytest.mark.parametrize('delay', [0.0, 0.05, 0.2, 0.137])
def test_delay_shifts_the_step(delay: float) -> None:
    t, v = step_response(ActuatorConfig(delay_s=delay))
    first_moved = t[np.argmax(v > 0.5)]
    assert first_moved == pytest.approx(0.1 + delay + 0.001, abs=1.5e-3)


@pytest.mark.parametrize('command, expected', [(0.02, 0.0), (-0.049, 0.0), (0.05, 0.05), (-0.3, -0.3)])
def test_deadband_zeroes_small_commands(command: float, expected: float) -> None:
    _, v = step_response(ActuatorConfig(deadband=0.05), amplitude=command)
    assert v[-1] == pytest.approx(expected)


@pytest.mark.parametrize('command, expected', [(0.5, 0.5), (2.0, 0.7), (-3.0, -0.7)])
def test_saturation_clips(command: float, expected: float) -> None:
    _, v = step_response(ActuatorConfig(saturation=0.7), amplitude=command)
    assert v[-1] == pytest.approx(expected)


@pytest.mark.parametrize('amplitude', [0.1, 0.3, 0.6])
def test_accel_limit_ramp_lengthens_with_step_size(amplitude: float) -> None:
    t, v = step_response(ActuatorConfig(accel_limit=1.5), amplitude=amplitude)
    slope = np.diff(v) / np.diff(t)
    assert slope.max() == pytest.approx(1.5, rel=1e-9)
    reached = t[np.argmax(v >= amplitude - 1e-12)]
    assert reached - 0.1 == pytest.approx(amplitude / 1.5, abs=2e-3)


@pytest.mark.parametrize('tau', [0.03, 0.072, 0.2])
@pytest.mark.parametrize('amplitude', [0.1, 0.5])
def test_lag_time_constant_from_step_response(tau: float, amplitude: float) -> None:
    t, v = step_response(ActuatorConfig(time_constant_s=tau), amplitude=amplitude)
    t63 = t[np.argmax(v >= amplitude * (1.0 - math.exp(-1.0)))] - 0.1
    assert t63 == pytest.approx(tau, abs=2e-3)  # independent of the amplitude, unlike a slew limit


@pytest.mark.parametrize('factor', [0.9, 1.1])
def test_scale_multiplies_actual_motion(factor: float) -> None:
    _, v = step_response(ActuatorConfig(scale=factor), amplitude=0.4)
    assert v[-1] == pytest.approx(0.4 * factor)


def test_plant_step_uses_actuator_response() -> None:
    config = PlantConfig(linear=ActuatorConfig(delay_s=0.07, deadband=0.01, accel_limit=2.0, time_constant_s=0.05),
                         angular=ActuatorConfig(delay_s=0.1, saturation=0.4, scale=1.05))
    plant = Plant(config, O0)
    rng = np.random.default_rng(4)
    dt = 0.01  # [s]
    commands = rng.uniform(-0.5, 0.5, (60, 2)).repeat(5, axis=0)
    t_cmd = dt * np.arange(len(commands))
    actual = np.array([plant.step(u, dt=dt)[3:] for u in commands])
    for i, channel in enumerate((config.linear, config.angular)):
        expected = actuator_response(t_cmd, commands[:, i], t_cmd + dt, channel, dt=dt)
        np.testing.assert_allclose(actual[:, i], expected, atol=1e-12)


def off_grid_commands(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """30 Hz command stamps with 1 ms timer jitter, random commands, and 50 Hz output times [s]."""
    rng = np.random.default_rng(seed)
    t_cmd = np.arange(60) / 30.0 + np.abs(rng.normal(0.0, 0.001, 60))
    return t_cmd, rng.uniform(-0.5, 0.5, 60), np.arange(1, 100) * 0.02 + 0.0038


@pytest.mark.parametrize('dt', [0.001, 0.01, 0.05])
@pytest.mark.parametrize('delay', [0.0, 0.043])
def test_effect_free_channel_holds_each_command_from_its_own_stamp(dt: float, delay: float) -> None:
    t_cmd, cmd, t_out = off_grid_commands(1)
    k = np.searchsorted(t_cmd + delay, t_out) - 1  # the latest command in effect before t
    expected = np.where(k >= 0, cmd[np.maximum(k, 0)], 0.0)
    actual = actuator_response(t_cmd, cmd, t_out, ActuatorConfig(delay_s=delay), dt=dt)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize('dt', [0.01, 0.05])
@pytest.mark.parametrize('tau', [0.03, 0.1])
def test_lag_is_exact_between_off_grid_commands(dt: float, tau: float) -> None:
    """The continuous lag of the held command, whatever dt: r + (y(t_k) − r) exp(−(t − t_k)/τ)."""
    t_cmd, cmd, t_out = off_grid_commands(2)
    state = [0.0]  # lag state at each command stamp
    for k in range(1, len(t_cmd)):
        state.append(cmd[k - 1] + (state[-1] - cmd[k - 1]) * math.exp(-(t_cmd[k] - t_cmd[k - 1]) / tau))
    k = np.searchsorted(t_cmd, t_out) - 1
    expected = cmd[k] + (np.array(state)[k] - cmd[k]) * np.exp(-(t_out - t_cmd[k]) / tau)
    actual = actuator_response(t_cmd, cmd, t_out, ActuatorConfig(time_constant_s=tau), dt=dt)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize('dt', [0.01, 0.05])
@pytest.mark.parametrize('t_step', [0.1, 0.1037])
def test_slew_limit_ramps_from_the_command_stamp(dt: float, t_step: float) -> None:
    t_out = np.arange(1, 600) * 0.001 + 0.0004
    actual = actuator_response(np.array([0.0, t_step]), np.array([0.0, 0.6]), t_out, ActuatorConfig(accel_limit=1.5),
                               dt=dt)
    np.testing.assert_allclose(actual, np.clip(1.5 * (t_out - t_step), 0.0, 0.6), rtol=0, atol=1e-12)


@pytest.mark.parametrize('o, v, w', [((0.3, 0.1), 0.2, 0.0), ((-0.2, 0.25), 0.0, 0.3), ((0.4, 0.15), -0.1, -0.2)])
def test_feature_motion_matches_interaction_matrix(o: tuple, v: float, w: float) -> None:
    """Finite-differenced 3-D projection against eq. (4): the error shrinks like dt."""
    y_c = 0.2
    errors = []
    for dt in (1e-3, 1e-4):
        plant = Plant(PlantConfig.ideal(y_c=y_c), np.array([o[0], o[1], 0.3, v, w]))
        before = plant.true_observation()[:2]
        after = plant.step(np.array([v, w]), dt=dt)[:2]
        errors.append(np.abs((after - before) / dt - interaction_matrix(*before, y_c) @ [v, w]).max())
    assert errors[0] < 1e-2
    assert errors[1] < errors[0] / 5.0


def test_pure_rotation_keeps_position_and_range() -> None:
    y_c = 0.2
    plant = Plant(PlantConfig.ideal(y_c=y_c), O0)
    horizontal_range = [y_c * math.hypot(1.0, O0[0]) / O0[1]]
    for _ in range(40):
        x, y = plant.step(np.array([0.0, 0.3]))[:2]
        horizontal_range.append(y_c * math.hypot(1.0, x) / y)
    np.testing.assert_allclose(plant.pose[:2], 0.0, atol=1e-15)
    np.testing.assert_allclose(horizontal_range, horizontal_range[0], rtol=1e-12)
    assert plant.pose[2] == pytest.approx(40 * 0.05 * 0.3)


def test_initial_feature_placement() -> None:
    o0 = np.array([0.5, 0.1, -math.pi / 6, 0.0, 0.0])
    plant = Plant(PlantConfig.ideal(), o0)
    np.testing.assert_allclose(plant.true_observation(), o0, atol=1e-14)
    np.testing.assert_allclose(np.hypot(*plant.feature_world[:2]), 2.0 * math.hypot(1.0, 0.5))
    np.testing.assert_allclose(plant.points_in_camera(plant.feature_world)[0], [1.0, 0.2, 2.0], atol=1e-14)


def test_straight_drive_reaches_the_feature_depth() -> None:
    plant = Plant(PlantConfig.ideal(), np.array([0.0, 0.1, 0.0, 0.0, 0.0]))  # depth 2 m
    for _ in range(20):
        o = plant.step(np.array([1.0, 0.0]))  # 1 m in 1 s
    assert o[1] == pytest.approx(0.2 / 1.0)


def test_gyro_bias_drifts_heading_and_scale_scales_rate() -> None:
    plant = Plant(PlantConfig(sensors=SensorConfig(gyro_bias=0.01, gyro_scale=1.1)), O0)
    for _ in range(100):
        o = plant.step(np.array([0.0, 0.2]))
    assert plant.imu_rate() == pytest.approx(1.1 * 0.2 + 0.01)
    assert o[2] == pytest.approx(5.0 * (1.1 * 0.2 + 0.01))
    assert plant.pose[2] == pytest.approx(5.0 * 0.2)


def test_camera_latency_shows_an_older_feature() -> None:
    latency = 0.1  # [s] two steps
    ideal, late = Plant(PlantConfig.ideal(), O0), Plant(PlantConfig(sensors=SensorConfig(camera_latency_s=latency)), O0)
    seen = [ideal.true_observation()[:2]]
    for _ in range(10):
        u = np.array([0.2, 0.1])
        seen.append(ideal.step(u)[:2])
        o = late.step(u)
    np.testing.assert_allclose(o[:2], seen[-3], atol=1e-14)


def test_bumps_kick_velocity() -> None:
    plant = Plant(PlantConfig(bumps=BumpConfig(rate_hz=2.0, linear=0.05, angular=0.0, pitch_rad=0.0)), O0, seed=3)
    kicked = [plant.step(np.zeros(2))[3] != 0.0 for _ in range(200)]
    assert 5 <= sum(kicked) <= 60  # about rate × duration = 20 bumps


def test_bump_pitch_shifts_image_y_then_decays() -> None:
    config = PlantConfig(bumps=BumpConfig(rate_hz=2.0, linear=0.0, angular=0.0, pitch_rad=0.03, pitch_decay_s=0.1))
    plant = Plant(config, O0, seed=3)
    dy = np.array([plant.step(np.zeros(2))[1] - O0[1] for _ in range(200)])
    np.testing.assert_allclose(plant.pose, 0.0)
    assert np.abs(dy).max() > 0.005
    assert np.median(np.abs(dy)) < np.abs(dy).max() / 3.0


def test_noise_is_reproducible_by_seed() -> None:
    config = PlantConfig.experiment()

    def run(seed: int) -> np.ndarray:
        plant = Plant(config, O0, seed=seed)
        return np.array([plant.step(np.array([0.1, 0.1])) for _ in range(20)])

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_deepcopy_is_independent() -> None:
    plant = Plant(PlantConfig.experiment(), O0)
    for _ in range(5):
        plant.step(np.array([0.1, 0.0]))
    twin = copy.deepcopy(plant)
    a = [twin.step(np.array([0.2, 0.1])) for _ in range(10)]
    b = [plant.step(np.array([0.2, 0.1])) for _ in range(10)]
    np.testing.assert_array_equal(a, b)
    twin.step(np.array([1.0, 1.0]))
    assert twin.time != plant.time


@pytest.mark.parametrize('preset', [PlantConfig.table1, PlantConfig.experiment, PlantConfig.ideal])
def test_dict_and_yaml_round_trip(preset) -> None:
    config = preset()
    assert PlantConfig.from_dict(config.to_dict()) == config
    assert PlantConfig.from_dict(yaml.safe_load(yaml.safe_dump(config.to_dict()))) == config


def test_experiment_noise_is_small() -> None:
    s = PlantConfig.experiment().sensors
    assert max(s.gyro_noise_std, s.odom_linear_noise_std, s.odom_angular_noise_std, s.feature_noise_std) <= 0.001


@pytest.mark.parametrize('data, field', [
    ({'T': 0.0}, 'PlantConfig.T'),
    ({'y_c': -0.2}, 'PlantConfig.y_c'),
    ({'linear': {'delay_s': -0.1}}, 'PlantConfig.linear.delay_s'),
    ({'angular': {'saturation': 0.0}}, 'PlantConfig.angular.saturation'),
    ({'linear': {'accel_limit': float('nan')}}, 'PlantConfig.linear.accel_limit'),
    ({'linear': {'scale': 0.0}}, 'PlantConfig.linear.scale'),
    ({'sensors': {'feature_noise_std': -1.0}}, 'PlantConfig.sensors.feature_noise_std'),
    ({'bumps': {'rate_hz': -1.0}}, 'PlantConfig.bumps.rate_hz'),
    ({'linear': {'lag': 0.1}}, 'PlantConfig.linear'),
    ({'colour': 'red'}, 'colour'),
    ({'seed': -1}, 'PlantConfig.seed'),
])
def test_bad_config_names_the_field(data: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field.replace('.', r'\.')):
        PlantConfig.from_dict(data)


@pytest.mark.parametrize('o0', [[0.5, 0.0, 0, 0, 0], [0.5, -0.1, 0, 0, 0], [0.5, 0.1, 0, 0], [np.nan, 0.1, 0, 0, 0]])
def test_bad_initial_state(o0: list) -> None:
    with pytest.raises(ValueError, match='o0'):
        Plant(PlantConfig.ideal(), np.array(o0, dtype=float))


@pytest.mark.parametrize('dt', [math.inf, -math.inf, math.nan, 1e6, 10.001, 0.0, -0.05])
def test_bad_step_length_names_dt(dt: float) -> None:
    plant = Plant(PlantConfig.table1(), O0)
    with pytest.raises(ValueError, match=r'^dt must be .*\(0\.0, 10\.0\]'):
        plant.step(np.array([0.1, 0.0]), dt=dt)
    with pytest.raises(ValueError, match=r'^dt must be'):
        actuator_response(np.array([0.0]), np.array([1.0]), np.array([1.0]), ActuatorConfig(), dt=dt)


@pytest.mark.parametrize('preset', [PlantConfig.table1, PlantConfig.experiment])
@pytest.mark.parametrize('latency', [0.0, 0.1])
def test_feature_behind_the_camera_is_not_seen(preset, latency: float) -> None:
    config = preset()
    config.sensors.camera_latency_s = latency
    plant = Plant(config, np.array([-0.3, 0.2, 0.0, 0.0, 0.0]))  # feature 1 m ahead
    seen = [plant.step(np.array([1.0, 0.0])) for _ in range(100)]  # drives 3.5 m (saturated) to 5 m
    assert np.all(np.isfinite(seen[10][:2]))
    assert plant.pose[0] > 3.0
    assert np.all(np.isnan(plant.true_observation()[:2])) and np.all(np.isnan(seen[-1][:2]))
    assert np.all(np.isfinite(seen[-1][2:]))


@pytest.mark.parametrize('kwargs, match', [
    ({'linear': {'delay_s': 0.1}}, r'PlantConfig\.linear must be of type ActuatorConfig, got dict; .*from_dict'),
    ({'linear': None}, r'PlantConfig\.linear must be of type ActuatorConfig, got NoneType'),
    ({'sensors': {}}, r'PlantConfig\.sensors must be of type SensorConfig, got dict; .*from_dict'),
    ({'bumps': ActuatorConfig()}, r'PlantConfig\.bumps must be of type BumpConfig, got ActuatorConfig'),
])
def test_config_sections_must_be_section_objects(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PlantConfig(**kwargs)


@pytest.mark.parametrize('t_cmd, cmd, t_out, name', [
    ([1.0, 0.0], [2.0, 1.0], [2.0], 't_cmd'),          # gave [0, 2] for t_out [0.5, 2]
    ([0.0, 1.0], [1.0, 2.0], [2.0, 0.5], 't_out'),     # gave [1, 1], not [2, 1]
    ([0.0, 1.0], [np.nan, 2.0], [2.0], 'cmd'),         # every later output NaN, even after a finite command
    ([0.0, np.inf], [1.0, 2.0], [2.0], 't_cmd'),
    ([0.0, 1.0], [1.0, 2.0], [np.nan], 't_out'),
])
def test_actuator_response_refuses_unsorted_or_non_finite_inputs_naming_them(t_cmd, cmd, t_out, name) -> None:
    with pytest.raises(ValueError, match=rf'^{name} must be'):
        actuator_response(np.array(t_cmd), np.array(cmd), np.array(t_out), ActuatorConfig(), dt=0.05)


def test_actuator_response_holds_the_last_of_equal_stamps() -> None:
    out = actuator_response(np.array([0.0, 1.0, 1.0]), np.array([1.0, 2.0, 3.0]), np.array([0.5, 2.0, 2.0]),
                            ActuatorConfig(), dt=0.05)
    np.testing.assert_array_equal(out, [1.0, 3.0, 3.0])


@pytest.mark.parametrize('seed', [np.int64(0), np.uint8(3)])
def test_numpy_integers_are_seeds(seed) -> None:
    np.testing.assert_array_equal(Plant(PlantConfig.experiment(), O0, seed=seed).observe(),
                                  Plant(PlantConfig.experiment(), O0, seed=int(seed)).observe())


def test_numpy_numbers_are_config_values_held_as_python_numbers() -> None:
    config = PlantConfig.from_dict({'T': np.float32(0.05), 'seed': np.int64(2),
                                    'linear': {'time_constant_s': np.float64(0.07)}})
    assert config.to_dict() == PlantConfig.from_dict({'T': float(np.float32(0.05)), 'seed': 2,
                                                      'linear': {'time_constant_s': 0.07}}).to_dict()
    assert type(config.T) is float and type(config.seed) is int and type(config.linear.time_constant_s) is float
    yaml.safe_dump(config.to_dict())


@pytest.mark.parametrize('seed', [1.5, -1, True, '3', np.bool_(True)])
def test_bad_plant_seed_names_seed(seed: object) -> None:
    with pytest.raises(ValueError, match=r'^seed must be a non-negative integer'):
        Plant(PlantConfig.table1(), O0, seed=seed)


@pytest.mark.parametrize('channel', [ActuatorConfig(), ActuatorConfig(time_constant_s=0.07),
                                     ActuatorConfig(delay_s=0.1, accel_limit=1.0, time_constant_s=0.07, scale=1.1)],
                         ids=['effect-free', 'lag', 'delay, slew, lag, scale'])
def test_with_no_command_the_channel_rests_on_initial(channel: ActuatorConfig) -> None:
    """Before, an empty command history (a recording in which the base got no command) raised IndexError."""
    t_out = np.array([0.0, 0.05, 1.0])
    np.testing.assert_array_equal(actuator_response([], [], t_out, channel, dt=0.05, initial=0.3),
                                  np.full(3, channel.scale * 0.3))


@pytest.mark.parametrize('linear, angular, o0, match', [
    (ActuatorConfig(saturation=0.3), ActuatorConfig(), [0.1, 0.2, 0, 0.5, 0],
     r'o0\[3\] \(v0\) = 0.5 m/s: no command sustains it: PlantConfig.linear.saturation = 0.3 .* saturation = 0.3 m/s$'),
    (ActuatorConfig(saturation=0.3, scale=1.5), ActuatorConfig(), [0.1, 0.2, 0, -0.46, 0],
     r'o0\[3\] \(v0\) = -0.46 m/s: .*PlantConfig.linear.saturation = 0.3 .* saturation = 0.45 m/s$'),
    (ActuatorConfig(deadband=0.1), ActuatorConfig(), [0.1, 0.2, 0, 0.05, 0],
     r'o0\[3\] \(v0\) = 0.05 m/s: no command sustains it: PlantConfig.linear.deadband = 0.1 .* deadband = 0.1 m/s$'),
    (ActuatorConfig(), ActuatorConfig(saturation=1.0), [0.1, 0.2, 0, 0, -1.2],
     r'o0\[4\] \(w0\) = -1.2 rad/s: no command sustains it: PlantConfig.angular.saturation = 1 '),
    (ActuatorConfig(), ActuatorConfig(deadband=0.2, saturation=0.1), [0.1, 0.2, 0, 0, 0.1],
     r'o0\[4\] \(w0\) = 0.1 rad/s: .*PlantConfig.angular.deadband = 0.2 '),
], ids=['beyond saturation', 'beyond scale x saturation', 'inside deadband', 'w0 beyond saturation',
        'deadband above saturation'])
def test_an_initial_velocity_no_command_sustains_is_refused(linear, angular, o0, match) -> None:
    """Before, the plant started at v0 and jumped to what the chain allows at the first held command."""
    with pytest.raises(ValueError, match=match):
        Plant(PlantConfig(linear=linear, angular=angular), np.array(o0, float))


@pytest.mark.parametrize('linear, angular, v0, w0, command', [
    (ActuatorConfig(saturation=0.3), ActuatorConfig(saturation=1.0), 0.3, -1.0, [0.3, -1.0]),
    (ActuatorConfig(saturation=0.3, scale=1.5), ActuatorConfig(deadband=0.1), 1.5 * 0.3, -0.1, [0.3, -0.1]),
    (ActuatorConfig(deadband=0.1, scale=0.7), ActuatorConfig(), 0.7 * 0.1, 0.0, [0.1, 0.0]),  # 0.07 / 0.7 < 0.1
    (ActuatorConfig(deadband=0.1, time_constant_s=0.07), ActuatorConfig(deadband=0.2, saturation=0.1), 0.0, 0.0,
     [0.0, 0.0]),
], ids=['at saturation', 'at scale x saturation, at deadband', 'at scale x deadband, rounded below it',
        'at rest inside deadbands'])
def test_an_initial_velocity_the_chain_sustains_holds_under_its_command(linear, angular, v0, w0, command) -> None:
    plant = Plant(PlantConfig(linear=linear, angular=angular), np.array([0.1, 0.2, 0.0, v0, w0]))
    for _ in range(3):
        np.testing.assert_allclose(plant.step(np.array(command))[3:], [v0, w0], rtol=1e-15, atol=0)
