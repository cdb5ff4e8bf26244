"""The simulated robot without ROS (`gpmpc_ros.robot.sim`): which starts it takes."""
import dataclasses
import math

import pytest

from gpmpc_ros.core.plant import ActuatorConfig, Plant, PlantConfig
from gpmpc_ros.robot.sim import check_initial_state

DEADBAND = dataclasses.replace(PlantConfig.experiment(), angular=ActuatorConfig(deadband=0.05, saturation=0.5))


@pytest.mark.parametrize('config, o0, message', [
    (PlantConfig.experiment(), [0.5, 0.07, 0.0, 0.2, 0.1], None),
    (PlantConfig.experiment(), [0.5, 0.07, 0.0, 0.0, 500.0], r'^parameter initial_state: w \[rad/s\] = 500 beyond ±100$'),
    (PlantConfig.experiment(), [0.5, 0.07, 0.0, -0.8, 0.0], r'^parameter initial_state: o0\[3\] \(v0\) = -0.8 m/s: .*0.7 m/s$'),
    (DEADBAND, [0.5, 0.07, 0.0, 0.0, 0.05], None),        # at the deadband's edge: held by a command at it
    (DEADBAND, [0.5, 0.07, 0.0, 0.0, 0.0], None),
    # accepted before, and then the plant refused it with its own names (o0, PlantConfig), not the parameter's
    (DEADBAND, [0.5, 0.07, 0.0, 0.0, 0.02],
     r'^parameter initial_state: o0\[4\] \(w0\) = 0.02 rad/s: no command sustains it: PlantConfig.angular.deadband'),
    (DEADBAND, [0.5, 0.07, 0.0, 0.0, -0.6], r'^parameter initial_state: o0\[4\] \(w0\) = -0.6 rad/s: .*saturation'),
    (PlantConfig.experiment(), [0.5, 0.07, 7.0, 0.0, 0.0], r'^parameter initial_state: theta \[rad\] = 7 beyond'),
    (PlantConfig.experiment(), [0.5, 0.07, math.inf, 0.0, 0.0], r'^parameter initial_state: non-finite entries'),
    (PlantConfig.experiment(), [0.5, 0.07, 0.0], r'^parameter initial_state must have 5 entries'),
])
def test_a_start_is_taken_exactly_when_the_plant_can_hold_it(config, o0, message):
    if message is None:
        start = check_initial_state('initial_state', o0, config)
        Plant(config, start)   # and the plant takes it
        return
    with pytest.raises(ValueError, match=message):
        check_initial_state('initial_state', o0, config)
