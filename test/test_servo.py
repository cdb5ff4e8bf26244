"""The servo loop: what `Servo.warm_up` loads and leaves alone, and the states it keeps from the controller."""
import subprocess
import sys

import numpy as np
import pytest

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.robot.servo import FAULTS, ClockWatch, Servo, status_kind

# In a fresh interpreter, so that no other test has already compiled the kernel.
LOADS_EVICTION = '''
from gpmpc_ros.core import gp
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.robot.servo import Servo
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


def _frames(servo: Servo, frames) -> list:
    """Commands for each (x, y, theta, v, w) frame, one every 1/30 s; refits as the node does them."""
    commands = []
    for k, (x, y, theta, v, w) in enumerate(frames):
        now = 1.0 + k / 30
        servo.on_heading(now, theta)
        servo.on_odom(now, v, w)
        commands.append(servo.on_feature(now, x, y))
        servo.after_command()
    return commands


GOOD = (0.3, 0.1, -0.2, 0.0, 0.0)


@pytest.mark.parametrize('bad, named', [
    ((1e300, 1e300, -0.2, 0.0, 0.0), 'feature x_i = 1e+300 beyond ±10'),   # every later command was zero
    ((0.3, -50.0, -0.2, 0.0, 0.0), 'feature y_i = -50 beyond ±10'),      # commands then jumped ±0.2
    ((0.3, 0.1, 1e12, 0.0, 0.0), 'heading = 1e+12 beyond ±62.8319 rad'),  # every later step failed
    ((0.3, 0.1, -0.2, 1e9, -1e9), 'odometry v = 1e+09 beyond ±10 m/s'),
    ((0.3, 0.1, -0.2, 0.0, 40.0), 'odometry w = 40 beyond ±35 rad/s'),
])
def test_an_implausible_state_stops_the_base_and_never_reaches_the_controller(bad, named):
    """The same commands as for a NaN feature in its place: a zero, then a fresh solve; the GP alike."""
    config = ControllerConfig.experiment(horizon=10)
    faulty, reference = Servo(Controller(config)), Servo(Controller(config))
    commands = _frames(faulty, [GOOD] * 3 + [bad] + [GOOD] * 4)
    expected = _frames(reference, [GOOD] * 3 + [(np.nan, *GOOD[1:])] + [GOOD] * 4)
    assert commands[3].status.startswith(f'implausible state ({named}')
    assert status_kind(commands[3].status) in FAULTS and not np.any(commands[3].u)
    assert [c.status for c in commands[4:]] == ['servoing'] * 4
    for got, want in zip(commands, expected):
        np.testing.assert_array_equal(got.u, want.u)
    for got, want in zip(faulty.controller.gp.training_data, reference.controller.gp.training_data):
        np.testing.assert_array_equal(got, want)


def test_a_step_without_a_finite_plan_is_a_fault_not_servoing():
    """A GP holding absurd data made zero inputs at cost NaN, published as `servoing`."""
    servo = Servo(Controller(ControllerConfig.experiment(horizon=10)))
    servo.controller.gp.add(np.array([*GOOD, 0.0, 0.0]), np.full(5, 1e300))   # as learnt before the guard
    command = _frames(servo, [GOOD])[0]
    assert command.status.startswith('controller failed (solve: no finite plan')
    assert status_kind(command.status) in FAULTS and not np.any(command.u)


@pytest.mark.parametrize('dead', ['feature', 'heading', 'odometry'])
def test_an_input_received_before_the_clock_jumped_back_is_stale(dead):
    """Before, an input received at 1004 s was 'fresh' at 904 s, until the clock caught up 100 s later."""
    servo = Servo(Controller(ControllerConfig.experiment(horizon=10)))
    assert _frames(servo, [GOOD] * 3)[-1].status == 'servoing'
    now = 1.0 + 2 / 30 - 100.0   # the clock restarts 100 s earlier; `dead` stops with the restart
    if dead != 'heading':
        servo.on_heading(now, GOOD[2])
    if dead != 'odometry':
        servo.on_odom(now, 0.0, 0.0)
    stop = servo.watchdog(now) if dead == 'feature' else servo.on_feature(now, *GOOD[:2])
    assert stop is not None and not np.any(stop.u)
    assert stop.status.startswith(f'{dead} received 100.0') and stop.status.endswith('(the clock jumped back)')


def _stamped(servo: Servo, now: float, offsets: tuple) -> str:
    """The status of a frame received at `now` [s] whose feature, heading and odometry are stamped
    `offsets` [s] from it (None: unstamped, 0)."""
    feature_ns, heading_ns, odometry_ns = (0 if d is None else round(1e9 * (now + d)) for d in offsets)
    servo.on_heading(now, GOOD[2], stamp_ns=heading_ns)
    servo.on_odom(now, 0.0, 0.0, stamp_ns=odometry_ns)
    assert servo.new_frame(feature_ns)
    return servo.on_feature(now, *GOOD[:2]).status


@pytest.mark.parametrize('offsets, status', [
    # a controller stalled 1.6 s with the gyro dead: its queued headings, received now, servoed on
    ((0.0, -1.5, 0.0), 'heading stamped more than 0.250 s before the feature (1.500 s)'),
    ((0.0, 0.0, -0.3), 'odometry stamped more than 0.250 s before the feature (0.300 s)'),
    ((-2.0, 0.0, 0.0), 'feature stamped more than 0.250 s before the heading (2.000 s)'),  # frames stamped 2 s late
    # within the timeout; kobuki stamps on receipt, ahead of the camera's exposure stamps
    ((0.0, -0.2, 0.04), 'servoing'),
    ((0.0, None, None), 'servoing'),   # unstamped: judged by receipt only
])
def test_inputs_whose_stamps_lie_further_apart_than_the_timeout_are_stale(offsets, status):
    """All received now, so fresh by receipt; before, each was servoed on."""
    servo = Servo(Controller(ControllerConfig.experiment(horizon=10)))
    statuses = [_stamped(servo, 10.0 + k / 30, (0.0, 0.0, 0.0)) for k in range(2)]
    statuses += [_stamped(servo, 10.0 + k / 30, offsets) for k in (2, 3)]
    statuses.append(_stamped(servo, 10.0 + 4 / 30, (0.0, 0.0, 0.0)))
    assert statuses == ['no heading yet', 'servoing', status, status, 'servoing']


def test_the_clock_watch_stops_without_clock_and_when_it_stops():
    watch = ClockWatch(stall_s=1.0, ahead_s=0.25)
    assert watch.stalled(0, 10.0) == 'no /clock yet (use_sim_time)'
    assert watch.stalled(5_000_000_000, 10.0) is None
    assert watch.stalled(5_000_000_000, 10.9) is None        # held while the sim renders or waits
    watch.commanded(10.9)                                    # an answer: the count starts again
    assert watch.stalled(5_000_000_000, 11.8) is None
    assert watch.stalled(5_000_000_000, 12.0) == '/clock stopped 1.1 s ago (use_sim_time)'
    assert watch.stalled(5_033_000_000, 12.1) is None        # it runs again
    # features still come, stamped on past the stopped clock (the lock-step one frame ahead is fine)
    assert watch.stalled(5_033_000_000, 12.2, stamp_ns=5_066_000_000) is None
    assert watch.stalled(5_033_000_000, 12.2, stamp_ns=5_300_000_000) == (
        'feature stamped 0.267 s after the clock (use_sim_time: /clock stopped?)')


@pytest.mark.parametrize('step_s, status', [(0.01, 'servoing'), (0.3, 'step ended with its feature older than')])
def test_a_command_whose_step_outlasted_the_timeout_is_zero(step_s, status):
    """The check the controller node makes after each step, in the Servo, so replay makes it too."""
    servo = Servo(Controller(ControllerConfig.experiment(horizon=10)))
    _frames(servo, [GOOD] * 2)
    _inputs(servo, 1.1, GOOD[2])
    command = servo.finished(servo.on_feature(1.1, *GOOD[:2]), 1.1 + step_s)
    assert command.status.startswith(status) and bool(np.any(command.u)) is (status == 'servoing')


@pytest.mark.parametrize('heading_ns, odom_ns, behind', [
    (None, None, False),          # neither stream seen yet: nothing to wait for
    (None, 900, True),            # the gyro still calibrating, odometry behind the frame
    (1000, 1000, False),          # both of the frame's own moment
    (1500, 1200, False),          # both newer
    (999, 1000, True),            # the frame's heading still on its way
    (0, 1000, True),              # an unstamped stream counts as seen, and behind
])
def test_a_feature_waits_for_the_streams_it_has_seen_to_reach_its_stamp(heading_ns, odom_ns, behind):
    servo = Servo(Controller(ControllerConfig.experiment('tmpc')))
    if heading_ns is not None:
        servo.on_heading(0.0, 0.0, stamp_ns=heading_ns)
    if odom_ns is not None:
        servo.on_odom(0.0, 0.0, 0.0, stamp_ns=odom_ns)
    assert servo.inputs_behind(1000) is behind


@pytest.mark.parametrize('status, stalled, new_misses, expected', [
    ('servoing', None, 0, (0, 'servoing')),
    ('reached', None, 0, (0, 'reached')),
    ('no heading yet', None, 0, (1, 'no heading yet')),
    ('servoing', None, 2, (1, '2 step(s) missed the 40 ms deadline')),
    ('implausible state (heading = 1e+12 beyond ±62.8319 rad (ten turns))', None, 0,
     (2, 'implausible state (heading = 1e+12 beyond ±62.8319 rad (ten turns))')),
    ('non-finite state', None, 3, (2, 'non-finite state')),   # before: WARN of the misses, hiding the fault
    ('servoing', '/clock stopped 1.2 s ago (use_sim_time)', 1, (2, '/clock stopped 1.2 s ago (use_sim_time)')),
])
def test_the_diagnostic_level_says_what_stops_the_base(status, stalled, new_misses, expected):
    from gpmpc_ros.robot.servo import diagnostic_level

    servo = Servo(Controller(ControllerConfig.experiment('tmpc')), deadline_s=0.04)
    servo.counters.last_status = status
    assert diagnostic_level(servo, stalled=stalled, new_misses=new_misses) == expected


def test_the_diagnostic_values_carry_the_counters_and_the_latency_percentiles():
    from gpmpc_ros.robot.servo import LatencyWindow, diagnostic_values

    servo = Servo(Controller(ControllerConfig.experiment('tmpc')))
    latency = LatencyWindow()
    for ms in (10.0, 20.0, 30.0):
        latency.add(ms)
    values = diagnostic_values(servo, step_ms=LatencyWindow(), step_cpu_ms=LatencyWindow(),
                               image_to_twist_ms=latency, image_to_twist_servoing_ms=LatencyWindow())
    assert all(isinstance(v, str) for v in values.values())
    assert (values['status'], values['steps'], values['state']) == ('waiting', '0', 'None')
    assert (values['image_to_twist_ms_n'], values['image_to_twist_ms_p50'], values['image_to_twist_ms_max']) == \
        ('3', '20.000', '30.000')
    assert (values['image_to_twist_servoing_ms_n'], values['step_ms_p50']) == ('0', 'nan')
