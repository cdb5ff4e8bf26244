"""The servo loop's start-up: what `Servo.warm_up` loads, and what it leaves alone."""
import subprocess
import sys

import numpy as np

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.nodes.servo import Servo

# In a fresh interpreter, so that no other test has already compiled the kernel.
LOADS_EVICTION = '''
from gpmpc_ros.core import gp
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.nodes.servo import Servo
assert not gp._remove_from_inverse_factor.signatures
Servo(Controller(ControllerConfig.experiment())).warm_up()
print(len(gp._remove_from_inverse_factor.signatures))
'''


def test_warm_up_loads_the_gp_eviction_kernel():
    out = subprocess.run([sys.executable, '-c', LOADS_EVICTION], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) >= 1


def test_warm_up_leaves_the_controllers_gp_and_warm_start_alone():
    controller = Controller(ControllerConfig.experiment())
    controller.gp.add(np.zeros(7), np.full(5, 1e-3))
    before = controller.gp.training_data
    servo = Servo(controller, fallback=Controller(ControllerConfig.experiment('tmpc')))
    servo.warm_up()
    after = controller.gp.training_data
    assert controller.gp.n_points == 1
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(controller.warm_start, 0.0)


def _inputs(servo: Servo, now: float, theta: float) -> None:
    servo.on_heading(now, theta)
    servo.on_odom(now, 0.0, 0.0)


def test_a_solve_after_a_rest_at_the_target_is_warm_and_after_a_stop_cold():
    """Zero inputs are nearly the plan just outside the tolerance; after a stale input they are not."""
    config = ControllerConfig.experiment()
    x, y, theta = config.o_star[:3]
    servo = Servo(Controller(config))
    _inputs(servo, 1.0, theta)
    assert servo.on_feature(1.0, x, y).status == 'reached'
    _inputs(servo, 1.1, theta + 0.05)   # out of the heading tolerance (0.035 rad)
    assert servo.on_feature(1.1, x, y).status == 'servoing'
    assert not servo.controller.stats['cold']
    assert servo.on_feature(2.0, x, y).status.startswith('heading older than')
    _inputs(servo, 2.1, theta + 0.05)
    assert servo.on_feature(2.1, x, y).status == 'servoing'
    assert servo.controller.stats['cold']
