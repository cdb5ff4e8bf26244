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
