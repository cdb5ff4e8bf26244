"""Controller: configuration errors, the Table 1 closed loop, and what the GP learns."""
import contextlib
import copy
import json
import math
import os
import pickle
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gpmpc_ros.analysis.paper_study import O0_TABLE1, metrics, simulate, start
from gpmpc_ros.core.adm import initial_state
from gpmpc_ros.core.controller import Controller, ControllerConfig, node_config, scenario_config
from gpmpc_ros.core.gp import ResidualGP, posterior
from gpmpc_ros.core.nominal import nominal_step
from gpmpc_ros.core.plant import Plant, PlantConfig


@pytest.mark.parametrize('overrides, name', [
    ({'horizon': -1}, 'horizon'),
    ({'horizon': 2.5}, 'horizon'),
    ({'horizon': 201}, 'horizon: must be <= 200'),
    ({'horizon': 10**9}, 'horizon: must be <= 200'),
    ({'Q': (1.0, -3.0, 0.5, 0.0, 0.0)}, 'Q'),
    ({'R': (0.01,)}, 'R'),
    ({'u_min': (1.0, -0.5), 'u_max': (-1.0, 0.5)}, 'u_min'),
    ({'box_min': (0.6, 0.0)}, 'box'),
    ({'o_star': (np.nan, 0.35, 0.5, 0.0, 0.0)}, 'o_star'),
    ({'kind': 'mppi'}, 'kind'),
    ({'propagation': 'exactish'}, 'propagation'),
    ({'T': 0.0}, 'T'),
    ({'cold_start_iterations': -1}, 'cold_start_iterations'),
    ({'solve_budget': -0.01}, 'solve_budget'),
    ({'solver_threads': 0}, 'solver_threads'),
    ({'solver_threads': 3}, 'solver_threads'),
])
def test_bad_configuration_names_the_parameter(overrides, name):
    with pytest.raises(ValueError, match=name):
        ControllerConfig.table1(**overrides)


@pytest.mark.parametrize('overrides, message', [
    ({'T': '0.05'}, "T: must be a real number (not a bool or a string), got '0.05'"),
    ({'eta': '1'}, 'eta: must be a real number'),
    ({'ahead_tolerance': 'x'}, 'ahead_tolerance: must be a real number'),
    ({'T': None}, 'T: must be a real number'),
    ({'T': True}, 'T: must be a real number'),
    ({'quantile': True}, 'quantile: must be a real number'),
    ({'propagation': ['paper']}, 'propagation: must be a string'),
    ({'terminal_hessian': [1]}, 'terminal_hessian: must be a string'),
    ({'Q': '1,3,0.5,0,0'}, 'Q: must be a sequence of real numbers'),
    ({'Q': (True, 3.0, 0.5, 0.0, 0.0)}, 'Q: must be a sequence of real numbers'),
    ({'horizon': True}, 'horizon: must be an integer'),
    ({'iterations': True}, 'iterations: must be an integer'),
    ({'solver_threads': True}, 'solver_threads: must be an integer'),
    ({'gp_learn_noise': 'no'}, 'gp_learn_noise: must be true or false'),
    ({'gp_learn_noise': 0.5}, 'gp_learn_noise: must be true or false'),
    ({'visibility_filter': 1}, 'visibility_filter: must be true or false'),
    # values the GP would refuse in Controller(), or a budget it could not hold (10**9: 52 GiB)
    ({'noise_var': (0.0,) * 5}, "noise_var: must be within the GP's noise_var_bounds"),
    ({'noise_var': (2.0,) * 5}, "noise_var: must be within the GP's noise_var_bounds"),
    ({'gp_budget': 10**9}, 'gp_budget: must be <= 2000'),
    # targets the camera cannot hold (the robot drove to a box edge), a goal never reached, a T no plant steps
    ({'o_star': (2.0, 0.35, 0.5, 0.0, 0.0)}, 'o_star: must be inside the visibility box'),
    ({'o_star': (-0.5, 0.39, 0.5, 0.0, 0.0)}, 'o_star: must be inside the visibility box'),
    ({'o_star': (-0.5, 0.0, 0.5, 0.0, 0.0)}, 'o_star: must be inside the visibility box box_min..box_max in x_i, '
                                             'y_i, with y_i > 0'),
    ({'o_star': (-0.5, -0.1, 0.5, 0.0, 0.0), 'box_min': (-0.58, -0.2)}, 'o_star: must be inside'),
    ({'goal_tolerance': (0.0, 0.0, 0.0)}, 'goal_tolerance: must be positive entries'),
    ({'goal_tolerance': (0.01, -0.01, 0.035)}, 'goal_tolerance: must be positive entries'),
    ({'T': 1e6}, "T: must be <= 10 s (the plant's longest step)"),
])
def test_a_value_of_the_wrong_type_or_beyond_the_gp_is_a_value_error_naming_the_parameter(overrides, message):
    with pytest.raises(ValueError, match='^' + re.escape(message)):
        ControllerConfig.table1(**overrides)


@pytest.mark.parametrize('values', [{'visibility_filter': np.bool_(False)}, {'horizon': np.int64(5)},
                                    {'T': np.float32(0.05)}, {'gp_budget': 2000},
                                    {'noise_var': (1e-8, 1.0, 1e-3, 1e-3, 1e-3)}])
def test_numpy_scalars_of_the_right_kind_and_values_at_the_limits_are_accepted(values):
    """numpy scalars are held as Python's (plain values in to_dict)."""
    config = ControllerConfig.table1(**values)
    held = {k: getattr(config, k) for k in values}
    assert held == {k: v.item() if isinstance(v, np.generic) else v for k, v in values.items()}
    assert all(not isinstance(v, np.generic) for v in config.to_dict().values())


@pytest.mark.parametrize('make', [
    lambda: ControllerConfig.from_dict({'horizn': 20}),
    lambda: ControllerConfig.experiment(horizn=5),
    lambda: ControllerConfig.table1(foo=1),
])
def test_an_unknown_parameter_is_named_by_every_constructor(make):
    with pytest.raises(ValueError, match=r"^unknown controller parameter\(s\) \['(horizn|foo)'\]"):
        make()


@pytest.mark.parametrize('values, message', [
    (None, 'controller parameters: must be a mapping'),
    ({'Q': ['1', '3', '0.5', '0', '0']}, 'Q: must be a sequence of real numbers'),
])
def test_from_dict_refuses_what_is_no_mapping_of_plain_values(values, message):
    with pytest.raises(ValueError, match='^' + re.escape(message)):
        ControllerConfig.from_dict(values)


@pytest.mark.parametrize('given', [np.array, list, tuple])
def test_sequences_are_held_as_tuples_of_python_floats(given):
    """An ndarray or a list was held as given: to_dict was no JSON, == and hash raised, and the validated
    config could be changed after (cfg.Q[1] = -3 reached the controller)."""
    Q = [np.float64(1.0), 3, np.float32(0.5), 0.0, 0.0]
    config = ControllerConfig.table1(Q=given(Q), box_min=given([-0.58, 0.0]))
    assert config.Q == (1.0, 3.0, float(np.float32(0.5)), 0.0, 0.0) and config.box_min == (-0.58, 0.0)
    assert all(type(v) is float for v in config.Q + config.box_min)
    assert config == ControllerConfig.table1(Q=(1.0, 3.0, 0.5, 0.0, 0.0)) and hash(config)
    json.dumps(config.to_dict())


def test_round_trip():
    cfg = ControllerConfig.experiment('qgpmpc')
    assert ControllerConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize('method', ['step', 'act'])
@pytest.mark.parametrize('o', [np.array([np.nan, 0.1, 0, 0, 0]), np.zeros(4), np.array([0, 0, np.inf, 0, 0]),
                               'abc', None, ['a', 0.1, 0, 0, 0], [[0.5], [0.1, 0, 0, 0]]],
                         ids=['nan', 'four', 'inf', 'string', 'None', 'a string entry', 'ragged'])
def test_bad_state_is_a_clear_error(o, method):
    """Before, a state numpy could not convert was its `could not convert string to float: 'abc'`."""
    with pytest.raises(ValueError, match=r'^o: expected 5 finite values \[x, y, theta, v, w\], got '):
        getattr(Controller(ControllerConfig.table1('tmpc')), method)(o)


@pytest.mark.parametrize('method', ['step', 'act', 'solve'])
@pytest.mark.parametrize('deadline', [math.nan, math.inf, 'soon', True, [1.0]])
def test_a_deadline_that_is_no_finite_number_is_refused_naming_it(method, deadline):
    """Before, NaN passed for no deadline and a string raised TypeError from deep in ilqr.solve."""
    controller = Controller(ControllerConfig.table1('gpmpc', iterations=3))
    o = np.asarray(O0_TABLE1)
    controller.step(o)
    reference = copy.deepcopy(controller)
    with pytest.raises(ValueError, match=r'^deadline: must be None or a finite time.perf_counter\(\) value \[s\], '
                                         rf'got {re.escape(repr(deadline))}$'):
        getattr(controller, method)(o, deadline=deadline)
    np.testing.assert_array_equal(controller.warm_start, reference.warm_start)   # refused before any work
    assert controller.gp.n_points == reference.gp.n_points


@pytest.fixture(scope='module')
def table1_runs():
    plant = PlantConfig.table1()
    return {kind: simulate(ControllerConfig.table1(kind), plant, steps=400) for kind in ('gpmpc', 'tmpc', 'qgpmpc')}


def test_gpmpc_reaches_the_table1_target_and_respects_the_box_better_than_tmpc(table1_runs):
    """The closed loop is chaotic in its last bits (one start ends differently in another
    process; likeliest source: alignment-dependent BLAS paths): over nine starts 1e-6 apart GPMPC had 0-5 samples outside
    the box (by at most 0.0041), T-MPC 4-16 (by 0.0023-0.051), and seed 0 alone once had GPMPC 5
    against T-MPC's 4. So the box is judged over three starts, which held by a wide margin in every
    measured run; the README reports the counts."""
    m = metrics(table1_runs['gpmpc'])
    assert m['settle_step'] is not None, m                  # inside the experiment tolerance, and stays
    assert all(v < 0.035 for v in m['static_error'].values()), m
    plant = PlantConfig.table1()
    starts = {kind: [metrics(simulate(ControllerConfig.table1(kind), plant, steps=400, o0=start(seed), seed=seed))
                     for seed in range(3)] for kind in ('gpmpc', 'tmpc')}
    outside = {kind: sum(r['visibility_violations'] for r in runs) for kind, runs in starts.items()}
    furthest = {kind: max(r['max_violation'] for r in runs) for kind, runs in starts.items()}
    assert outside['tmpc'] > 2 * outside['gpmpc'], outside            # T-MPC leaves the box (Fig. 4a)
    assert furthest['gpmpc'] < 0.5 * furthest['tmpc'], furthest       # GPMPC leaves it by far less


def test_each_executed_plan_is_saturated_predicted_and_no_dearer_than_its_warm_start():
    controller = Controller(ControllerConfig.table1('gpmpc'))
    cfg = controller.config
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o, clipped, kept = plant.observe(), 0, 0
    for _ in range(120):
        warm_start = controller.warm_start
        u = controller.step(o)
        problem = controller.problem()          # the GP the solve used: step learns before it solves
        plan = controller.prediction.inputs
        S, cost = problem.trajectory(initial_state(o), plan)
        assert np.all(plan >= np.asarray(cfg.u_min)) and np.all(plan <= np.asarray(cfg.u_max))
        np.testing.assert_array_equal(u, plan[0])
        np.testing.assert_allclose(controller.prediction.mean, S[:, :5], rtol=0, atol=1e-12)   # of the applied inputs
        assert controller.stats['cost'] == pytest.approx(cost, rel=1e-12)
        assert cost <= problem.trajectory(initial_state(o), warm_start)[1] + 1e-9
        clipped += bool(np.any(np.abs(plan) == np.asarray(cfg.u_max)))
        kept += controller.stats['kept_warm_start']
        o = plant.step(u)
    assert clipped > 20          # the approach saturates, so the comparison is exercised
    assert kept >= 1             # and the warm start was the cheaper plan at least once


@pytest.mark.parametrize('o0', [[0.55, 0.143, 0.0, 0.0, 0.0], [0.55, 0.332, 0.0, 0.0, 0.0]])
def test_from_rest_a_plan_cheaper_than_standing_still_is_executed(o0):
    """T-MPC from these starts at rest: saturating the solver's plan made it dearer than the zero warm
    start, the zero inputs were kept, the state stayed as it was and every later step repeated it:
    zero for all 400 steps, the error as at the start (4 of 120 grid starts, all at x_i = 0.55)."""
    controller = Controller(ControllerConfig.table1('tmpc'))
    plant = Plant(PlantConfig.table1(), np.array(o0))
    o = plant.observe()
    standing_still = controller.problem().trajectory(initial_state(o), np.zeros_like(controller.warm_start))[1]
    u = controller.step(o)
    assert np.any(u != 0.0)
    assert controller.stats['cost'] < standing_still and not controller.stats['kept_warm_start']
    for _ in range(20):
        o = plant.step(u)
        u = controller.step(o)
    assert np.linalg.norm(o[:2] - np.asarray(o0[:2])) > 0.05    # it got going


def test_quadratic_terminal_cost_leaves_a_larger_static_error(table1_runs):
    gp, q = metrics(table1_runs['gpmpc'])['static_error'], metrics(table1_runs['qgpmpc'])['static_error']
    assert q['theta'] > gp['theta']
    assert np.hypot(q['x'], q['y']) > np.hypot(gp['x'], gp['y'])


def test_gp_residual_converges_to_the_plant_residual():
    """After learning, m + mu_h predicts the eq. (64) plant far better than m alone."""
    cfg = ControllerConfig.table1('gpmpc')
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    errors = []
    for k in range(100):       # by step 100 some starts are at rest, with no lag left to see
        u = ctrl.step(o)
        o_next = plant.step(u)
        if k >= 50:
            z = np.concatenate([o, u])
            mean = posterior(z, *ctrl.gp.kernel_arrays(), 0)[0]
            nominal = nominal_step(o, u, cfg.T, cfg.y_c)
            errors.append((np.abs(o_next - nominal), np.abs(o_next - nominal - mean)))
        o = o_next
    nominal_err, gp_err = np.mean(errors, axis=0)
    assert nominal_err[3:].max() > 1e-2                      # the lag is there to be learned
    assert np.all(gp_err[3:] < 0.2 * nominal_err[3:])        # velocities: the residual is learned
    assert np.all(gp_err[:2] <= nominal_err[:2])


def test_tmpc_has_no_gp_and_no_covariance():
    ctrl = Controller(ControllerConfig.table1('tmpc'))
    ctrl.step(O0_TABLE1)
    assert ctrl.gp is None
    np.testing.assert_array_equal(ctrl.prediction.std, 0.0)
    with pytest.raises(ValueError, match='T-MPC'):
        ctrl.save('x.npz')


@pytest.mark.parametrize('make', ['construct', 'load'])
def test_tmpc_refuses_a_gp(tmp_path, make):
    """T-MPC given a GP had run as GPMPC (GP plans, non-zero std) and saved it."""
    Controller(ControllerConfig.table1('gpmpc')).save(tmp_path / 'gp.npz')
    config = ControllerConfig.table1('tmpc')
    if make == 'construct':
        with pytest.raises(ValueError, match="^kind: 'tmpc' .* takes no GP"):
            Controller(config, gp=ResidualGP.load(tmp_path / 'gp.npz'))
    else:
        with pytest.raises(ValueError, match="gp.npz: kind 'tmpc': the T-MPC controller has no GP to load"):
            Controller.load(tmp_path / 'gp.npz', config)


@pytest.mark.parametrize('make', ['construct', 'load'])
def test_a_gp_of_other_dimensions_is_refused_naming_them(tmp_path, make):
    """Loaded, a 3-input, 2-output GP failed at the first step: 'operands could not be broadcast'."""
    ResidualGP(n_inputs=3, n_outputs=2).save(tmp_path / 'gp.npz')
    with pytest.raises(ValueError, match=r'^(gp|.*gp\.npz): 3 inputs and 2 outputs, the controller needs 7 inputs'):
        if make == 'construct':
            Controller(ControllerConfig.table1('gpmpc'), gp=ResidualGP.load(tmp_path / 'gp.npz'))
        else:
            Controller.load(tmp_path / 'gp.npz', ControllerConfig.table1('gpmpc'))


@pytest.mark.parametrize('config, message', [
    (ControllerConfig.experiment(gp_budget=50), r'^gp: its GP keeps up to 200 points, gp_budget is 50'),
    (ControllerConfig.table1('gpmpc'), r'^gp: its GP learnt transitions of T = 0.0333333 s, the controller steps '
                                       r'at T = 0.05 s'),
])
def test_a_gp_given_to_the_constructor_is_checked_as_load_checks_it(tmp_path, config, message):
    """The constructor took a GP that `load` refused: the config's gp_budget and T were then not the GP's."""
    Controller(ControllerConfig.experiment()).save(tmp_path / 'gp.npz')
    with pytest.raises(ValueError, match=message):
        Controller(config, gp=ResidualGP.load(tmp_path / 'gp.npz'))


def test_saved_gp_survives_a_restart(tmp_path):
    cfg = ControllerConfig.table1('gpmpc')
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(30):
        o = plant.step(ctrl.step(o))
    ctrl.save(tmp_path / 'gp.npz')
    restored = Controller.load(tmp_path / 'gp.npz', cfg)
    assert restored.gp.n_points == ctrl.gp.n_points == 29
    np.testing.assert_allclose(restored.solve(o), Controller.load(tmp_path / 'gp.npz', cfg).solve(o))


def _experiment_walk(controller, steps, *, at=None, jump=None):
    """`steps` steps of the experiment's start drifting slowly (no plant: only what is learnt matters),
    `jump` (5,) added to the state at step `at`."""
    o0 = np.array([0.5, 0.07, -np.pi / 6, 0.0, 0.0])
    for k in range(steps):
        o = o0 + k * np.array([-0.002, 0.001, 0.004, 0.0, 0.0])
        controller.step(o + (jump if k == at else 0.0))


@pytest.mark.parametrize('jump, skipped', [
    ([2.0, 0, 0, 0, 0], 2),       # the feature across more than the whole box (0.96 wide), and back
    ([0, 0.5, 0, 0, 0], 2),       # ... of its height 0.26
    ([0, 0, 2.0, 0, 0], 2),       # the heading more than a quarter turn off
    # v, w more than twice the input range (0.4) from the command; the model's next v, w is the next
    # command's, so the transition out of it has an ordinary residual and is learnt
    ([0, 0, 0, 1.0, 0], 1),
    ([0, 0, 0, 0, -1.0], 1),
])
def test_learn_skips_a_transition_no_model_error_of_one_sample_explains(jump, skipped):
    """Into (and out of) one bad measurement: not learnt, nor in the visibility filter's margin."""
    clean, jumped = (Controller(ControllerConfig.experiment(horizon=10)) for _ in range(2))
    _experiment_walk(clean, 8)
    _experiment_walk(jumped, 8, at=4, jump=np.array(jump, float))
    assert (clean.stats['skipped_transitions'], jumped.stats['skipped_transitions']) == (0, skipped)
    assert jumped.gp.n_points == clean.gp.n_points - skipped == 7 - skipped
    residuals = jumped.gp.training_data[1]
    assert not np.any(jumped.implausible_residuals(residuals))
    assert np.max(jumped._model_errors) == pytest.approx(np.max(clean._model_errors), abs=0.02)


def test_learn_skips_a_non_finite_residual():
    """A feature at 1e300, acted on, then left: m(o) overflows to inf (gp.add used to raise on every later step)."""
    controller = Controller(ControllerConfig.experiment(horizon=10))
    o = np.array([0.5, 0.07, -0.5, 0.0, 0.0])
    controller.learn(np.array([1e300, 1e300, -0.5, 0.0, 0.0]), np.array([0.2, 0.2]), o)
    assert controller.stats['skipped_transitions'] == 1 and controller.gp.n_points == 0


def test_learn_skips_nothing_on_table1(learned):
    controller, _ = learned
    assert controller.stats['skipped_transitions'] == 0 and controller.gp.n_points == 14


def test_a_failed_step_leaves_nothing_behind_for_the_next_one():
    """A solve without a finite plan is a ValueError, and the next step starts afresh (a NaN warm start
    had been carried on), exactly as after a reset."""
    controller = Controller(ControllerConfig.experiment(horizon=10))
    _experiment_walk(controller, 3)
    o = np.array([0.49, 0.072, -0.5, 0.0, 0.0])
    reference = copy.deepcopy(controller)
    controller._U[:] = np.nan     # what a NaN in the solver had left
    with pytest.raises(ValueError, match='no finite plan'):
        controller.step(o)
    np.testing.assert_array_equal(controller.warm_start, 0.0)
    reference.learn(*reference._last, o)   # the failed step learnt the transition into o first
    reference.reset(keep_gp=True)
    u = controller.step(o + 0.001)
    np.testing.assert_array_equal(u, reference.step(o + 0.001))
    assert np.isfinite(controller.stats['cost'])


@pytest.mark.parametrize('kind, o', [
    ('tmpc', np.array([0.5, 0.1, 1e200, 0.0, 0.0])),     # a heading this large: a horizon of NaN derivatives
    ('gpmpc', np.array([0.5, 0.1, 1e160, 0.0, 0.0])),
])
def test_a_numerical_failure_of_a_step_is_a_value_error_naming_it_and_resets(kind, o):
    """numba's LinAlgError 'Array must not contain infs or NaNs' had named neither the solve nor the state."""
    controller = Controller(ControllerConfig.table1(kind))
    sane = np.array([0.5, 0.1, 0.0, 0.0, 0.0])
    reference = copy.deepcopy(controller)
    reference.step(sane)
    controller.step(sane)
    with pytest.raises(ValueError, match=r'^solve: numerical failure from o = \[0\.5, 0\.1, 1e\+\d+, 0\.0, 0\.0\]: '
                                         r'backward pass of iteration 1: non-finite .* along the trajectory') as info:
        controller.step(o)
    assert not isinstance(info.value, np.linalg.LinAlgError)   # one type, ValueError, for every failed solve
    np.testing.assert_array_equal(controller.warm_start, 0.0)
    reference.learn(*reference._last, o)   # the failed step learnt the transition into o first
    reference.reset(keep_gp=True)
    np.testing.assert_array_equal(controller.step(sane), reference.step(sane))


def test_background_refits_do_not_run_a_script_without_a_main_guard_anew(tmp_path):
    """Spawned, the refit worker imported the script as its __main__: an unguarded body ran again in it
    (its marker written twice), then died starting a worker of its own, and the refit 'failed'."""
    marker = tmp_path / 'ran.txt'
    script = tmp_path / 'study.py'
    script.write_text('import os\n'
                      'from gpmpc_ros.core import refit_pool\n'
                      f'with open({str(marker)!r}, "a") as f:\n'
                      '    f.write(f"{os.getpid()}\\n")\n'
                      'print(refit_pool.refit_pool().submit(os.getpid).result(), flush=True)\n'
                      'refit_pool.stop_background_refits()\n')
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    ran_in = marker.read_text().split()
    assert len(ran_in) == 1 and ran_in != run.stdout.split()   # once, in the script's process, not the worker's


def test_load_refuses_a_gp_of_another_budget_naming_both(tmp_path):
    """Before, a gp_budget of 50 loaded a 200-point GP and ran with 200, without a word."""
    Controller(ControllerConfig.experiment()).save(tmp_path / 'gp.npz')
    with pytest.raises(ValueError, match=r'gp.npz: its GP keeps up to 200 points, gp_budget is 50: set gp_budget '
                                         r'to 200, or name another gp_file'):
        Controller.load(tmp_path / 'gp.npz', ControllerConfig.experiment(gp_budget=50))


def test_load_refuses_a_gp_learnt_at_another_sample_time(tmp_path):
    """Before, a GP of the experiment's 30 Hz transitions loaded under table1's T = 0.05 s without a word."""
    Controller(ControllerConfig.experiment()).save(tmp_path / 'gp.npz')
    assert ResidualGP.load(tmp_path / 'gp.npz').sample_period == pytest.approx(1.0 / 30.0)
    with pytest.raises(ValueError, match=r'gp.npz: its GP learnt transitions of T = 0.0333333 s, the controller '
                                         r'steps at T = 0.05 s \(another scenario\?\)'):
        Controller.load(tmp_path / 'gp.npz', ControllerConfig.table1('gpmpc'))


@pytest.mark.parametrize('rules', [dict(gp_refit_every=25), dict(gp_keep='recent'), dict(gp_learn_noise=False)])
def test_a_loaded_gp_learns_on_under_the_configs_rules(tmp_path, rules):
    """Before, the file's refit_every, keep and learn_noise held, and the config's went unused."""
    Controller(ControllerConfig.experiment()).save(tmp_path / 'gp.npz')
    config = ControllerConfig.experiment(**rules)
    loaded = Controller.load(tmp_path / 'gp.npz', config).gp.learning_rules
    assert loaded == {'refit_every': config.gp_refit_every, 'keep': config.gp_keep,
                      'learn_noise': config.gp_learn_noise}
    assert loaded != ResidualGP.load(tmp_path / 'gp.npz').learning_rules


def test_a_gp_saved_without_its_sample_time_still_loads(tmp_path):
    """Files saved before the sample time was recorded hold none: they load as before."""
    Controller(ControllerConfig.experiment()).save(tmp_path / 'new.npz')
    with np.load(tmp_path / 'new.npz') as f:
        np.savez(tmp_path / 'gp.npz', **{key: f[key] for key in f.files if key != 'sample_period'})
    assert ResidualGP.load(tmp_path / 'gp.npz').sample_period is None
    assert Controller.load(tmp_path / 'gp.npz', ControllerConfig.table1('gpmpc')).gp.n_points == 0


def test_load_refuses_a_gp_that_learnt_a_bad_measurement(tmp_path):
    """A model saved before `learn` skipped such transitions kept a restarted node failing."""
    config = ControllerConfig.experiment()
    controller = Controller(config)
    controller.gp.add(np.array([0.5, 0.07, -0.5, 0.0, 0.0, 0.1, 0.1]), np.full(5, 1e300))
    controller.save(tmp_path / 'gp.npz')
    with pytest.raises(ValueError, match=r'gp.npz: 1 of its 1 residuals are beyond one sample.*not loaded'):
        Controller.load(tmp_path / 'gp.npz', config)


def test_background_refit_is_adopted():
    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=5)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    start = ctrl.gp.log_params
    for _ in range(40):
        o = plant.step(ctrl.step(o))
    ctrl._refit is None or ctrl._refit.result()       # let a pending fit finish
    o = plant.step(ctrl.step(o))
    assert not np.allclose(ctrl.gp.log_params, start)


@pytest.mark.parametrize('duplicate', [copy.deepcopy, lambda c: pickle.loads(pickle.dumps(c))],
                         ids=['deepcopy', 'pickle'])
def test_a_controller_with_a_refit_in_flight_copies_without_it(duplicate):
    """Before, pickle and deepcopy raised `cannot pickle '_thread.RLock' object` (the refit's Future)."""
    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=5)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    while ctrl.stats.get('gp_refit') != 'started':
        o = plant.step(ctrl.step(o))
    twin = duplicate(ctrl)
    assert ctrl._refit is not None and twin._refit is None       # the refit in flight stays the original's
    np.testing.assert_array_equal(twin.gp.log_params, ctrl.gp.log_params)
    np.testing.assert_array_equal(twin.warm_start, ctrl.warm_start)
    twin.step(o)
    assert twin.stats['gp_refit'] == 'started'                     # due, so the copy starts its own
    for refit in (twin._refit, ctrl._refit):
        refit.result(timeout=60.0)
    assert twin.adopt_refit() == 'adopted' and ctrl.adopt_refit() == 'adopted'


def test_steps_without_background_refits_leave_them_to_manage_refits():
    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=5)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(8):
        o = plant.step(ctrl.step(o, background=False))
    assert ctrl._refit is None and ctrl.gp.refit_due     # due, not started by a step
    assert ctrl.manage_refits() == 'started'
    ctrl._refit.result()                                # finished, not adopted
    params = ctrl.gp.log_params
    for _ in range(3):
        o = plant.step(ctrl.step(o, background=False))
        assert ctrl.stats['gp_refit'] == '' and np.array_equal(ctrl.gp.log_params, params)
    assert ctrl.manage_refits() == 'adopted' and not np.allclose(ctrl.gp.log_params, params)


def test_background_refit_runs_in_another_process_and_matches_the_inline_fit():
    from gpmpc_ros.core import refit_pool

    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=10 ** 6)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(30):
        o = plant.step(ctrl.step(o))
    job = ctrl.gp.refit_job()
    expected = ctrl.gp.optimise_log_params()
    pool = refit_pool.refit_pool()
    np.testing.assert_allclose(pool.submit(job).result(), expected, rtol=1e-9, atol=1e-12)
    assert pool.submit(os.getpid).result() != os.getpid()


def test_refits_run_at_idle_priority():
    from gpmpc_ros.core import refit_pool

    worker = refit_pool.refit_pool().submit(os.getpid).result()
    assert os.sched_getscheduler(worker) == os.SCHED_IDLE
    assert os.sched_getscheduler(0) != os.SCHED_IDLE  # the controller's own process keeps its policy


def test_a_dead_refit_worker_is_reported_and_replaced():
    from gpmpc_ros.core import refit_pool

    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=5)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    worker = refit_pool.refit_pool().submit(os.getpid).result()
    ctrl._refit = refit_pool.refit_pool().submit(time.sleep, 5.0)
    os.kill(worker, signal.SIGKILL)
    with contextlib.suppress(Exception):
        ctrl._refit.exception(timeout=10.0)
    assert ctrl.adopt_refit() == 'failed'
    for _ in range(20):  # the next refits run in a new worker
        o = plant.step(ctrl.step(o))
    ctrl._refit is None or ctrl._refit.result(timeout=30.0)
    assert ctrl.adopt_refit() in ('adopted', None) and ctrl.stats['gp_refit'] in ('', 'started', 'adopted')
    assert refit_pool.refit_pool().submit(os.getpid).result() != worker


def test_stopping_refits_does_not_wait_for_the_refit_in_flight():
    from gpmpc_ros.core import refit_pool

    cfg = ControllerConfig.table1('gpmpc', gp_refit='background', gp_refit_every=5)
    ctrl = Controller(cfg)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    worker = refit_pool.refit_pool().submit(os.getpid).result()
    # a refit that would outlast the test: exit used to wait for it (at SCHED_IDLE, as long as the cores were busy)
    ctrl._refit = refit_pool.refit_pool().submit(time.sleep, 600.0)
    t0 = time.monotonic()
    refit_pool.stop_background_refits()
    assert time.monotonic() - t0 < 60.0
    with pytest.raises(ProcessLookupError):
        os.kill(worker, 0)
    assert ctrl.adopt_refit() == 'failed'
    o = plant.observe()
    for _ in range(20):  # the controller goes on; refits start in a new worker
        o = plant.step(ctrl.step(o))
    assert refit_pool.refit_pool().submit(os.getpid).result() != worker
    refit_pool.stop_background_refits()


def test_study_seeds_start_a_little_apart_and_aggregate(tmp_path):
    from gpmpc_ros.analysis.paper_study import START_SPREAD, run_study, start

    np.testing.assert_array_equal(start(0), O0_TABLE1)
    assert start(3)[0] - O0_TABLE1[0] == pytest.approx(3 * START_SPREAD)
    results, runs = run_study(steps=3, seeds=2, snapshot_steps=(), progress=False)
    for kind, m in results['controllers'].items():
        assert len(m['per_seed']) == 2 and len(runs[kind]) == 2
        assert m['visibility_violations'] == max(s['visibility_violations'] for s in m['per_seed'])


def test_a_cold_solve_runs_its_own_iterations_and_drives_forward_from_the_experiment_start():
    """From no warm start, C = 2 iterations planned the experiment's o_0 out of the box (before
    saturation) and began by reversing, which in a real-time start pushed the tag out of the image;
    the cold solve runs `cold_start_iterations` and drives forward, after which steps are C again."""
    o0 = np.array([0.5, 0.07, -np.pi / 6, 0.0, 0.0])
    plans = {}
    for cold in (2, 50):
        controller = Controller(ControllerConfig.experiment('gpmpc', iterations=2, cold_start_iterations=cold))
        controller.step(o0)
        assert controller.stats['cold']
        plans[cold] = (controller.prediction.inputs[0, 0], controller.stats['cost'], controller.stats['iterations'])
        controller.step(o0)
        assert not controller.stats['cold'] and controller.stats['iterations'] <= 2
        controller.reset(keep_gp=True)
        controller.step(o0)
        assert controller.stats['cold']
    assert plans[2][0] < 0.0 < plans[50][0], plans        # first speed command: reversing against forward
    assert plans[50][2] > 2, plans


@pytest.mark.parametrize('scenario, iterations', [('experiment', 10), ('table1', 2)])
def test_zero_iterations_keep_the_scenario_presets(scenario, iterations):
    config = scenario_config(scenario, iterations=0, cold_start_iterations=0)
    assert config.iterations == iterations
    assert scenario_config(scenario, iterations=3).iterations == 3


@pytest.mark.parametrize('budget, deadline', [(1e-9, None), (0.0, 0.0), (10.0, 0.0), (1e-9, 1e12)])
def test_a_solve_budget_or_a_step_deadline_cuts_warm_solves_but_not_the_cold_one(budget, deadline):
    """The earlier of the config's budget and the step's deadline (a perf_counter value) counts."""
    o0 = np.array([0.5, 0.07, -np.pi / 6, 0.0, 0.0])
    controller = Controller(ControllerConfig.experiment('gpmpc', solve_budget=budget))
    controller.step(o0, deadline=deadline)
    assert controller.stats['cold'] and controller.stats['iterations'] > 1
    for _ in range(3):
        controller.step(o0, deadline=deadline)
        assert controller.stats['iterations'] == 1


@pytest.mark.parametrize('scenario', ['experimnt', 'Table1', ''])
def test_an_unknown_scenario_is_refused_by_name(scenario):
    """Before, any scenario other than 'experiment' ran Table 1's preset without a word (gpmpc replay)."""
    with pytest.raises(ValueError, match=rf"^scenario: must be one of \('experiment', 'table1'\), got '{scenario}'$"):
        node_config({'scenario': scenario})


def test_node_config_values_override_the_yaml_section():
    config = node_config({'scenario': 'experiment', 'solve_budget': 0.01, 'horizon': 15}, solve_budget=0.0)
    assert config.solve_budget == 0.0 and config.horizon == 15


def test_cold_start_iterations_default_to_c_outside_the_experiment_preset():
    assert ControllerConfig.experiment().cold_start_iterations == 50
    controller = Controller(ControllerConfig.table1('gpmpc'))
    controller.step(O0_TABLE1)
    assert controller.stats['cold'] and controller.stats['iterations'] <= ControllerConfig.iterations


def _experiment_transitions(controller: Controller, steps: int, *, ahead: bool) -> Plant:
    plant = Plant(PlantConfig.experiment(), np.array([0.5, 0.07, -np.pi / 6, 0.0, 0.0]))
    o = plant.observe()
    for _ in range(steps):
        if ahead:
            u = controller.act(o)
            controller.prepare()
        else:
            u = controller.step(o)
        o = plant.step(u)
    return plant


def test_act_answers_the_predicted_state_with_the_prepared_input_and_learns_in_prepare():
    controller = Controller(ControllerConfig.experiment('gpmpc'))
    _experiment_transitions(controller, 20, ahead=True)
    assert controller.stats['ahead']
    prepared, points = controller.prepared, controller.gp.n_points
    cfg = controller.config
    u = controller.act(prepared.o)
    np.testing.assert_allclose(u, np.clip(prepared.u, cfg.u_min, cfg.u_max), atol=1e-12)
    assert controller.gp.n_points == points          # nothing learnt before the command is out
    controller.prepare()
    assert controller.gp.n_points == points + 1
    for _ in range(30):     # a solve that kept its warm start, or whose first input the visibility
        # filter moved, has no gain of its own (feedforward)
        if not controller.stats['kept_warm_start'] and controller.stats['visibility'] == 'inside':
            break
        controller.act(controller.prepared.o)
        controller.prepare()
    # the feedback is the iLQR gain on the difference, saturated
    prepared = controller.prepared
    delta = np.array([2e-3, -1e-3, 3e-3, 0.0, 0.0])
    u = controller.act(prepared.o + delta)
    np.testing.assert_allclose(u, np.clip(prepared.u + prepared.gain @ delta, cfg.u_min, cfg.u_max), atol=1e-12)
    assert np.any(prepared.gain)


def test_act_solves_in_full_when_the_state_is_far_from_its_prediction():
    controller = Controller(ControllerConfig.experiment('gpmpc', ahead_tolerance=0.01))
    _experiment_transitions(controller, 20, ahead=True)
    o = controller.prepared.o + np.array([0.0, 0.0, 0.02, 0.0, 0.0])
    controller.act(o)
    assert not controller.stats['ahead'] and controller.stats['iterations'] >= 1
    assert controller.prediction.mean[0] == pytest.approx(o)


def test_solving_ahead_learns_the_same_transitions_and_servos_towards_the_target():
    # It reached the tolerance in 3 of 5 real-time runs (README), and within 400 steps here in one
    # environment but not in a fresh clone: asserted is that it closes the loop, not how well.
    ahead, plain = (Controller(ControllerConfig.experiment('gpmpc')) for _ in range(2))
    plant = _experiment_transitions(ahead, 400, ahead=True)
    error = np.abs(plant.observe()[:3] - np.asarray(ahead.config.o_star[:3]))
    assert np.all(error < 5 * np.asarray(ahead.config.goal_tolerance)), error   # from (0.65, 0.13, 0.52)
    _experiment_transitions(plain, 30, ahead=False)
    other = Controller(ControllerConfig.experiment('gpmpc'))
    _experiment_transitions(other, 30, ahead=True)
    # every observed transition is learnt once, whichever way the steps were split
    assert other.gp.n_points == plain.gp.n_points == 29


def test_node_config_reads_the_nodes_parameters_over_the_scenario_preset():
    config = node_config({'scenario': 'table1', 'kind': 'qgpmpc', 'horizon': 5, 'Q': [1.0, 2.0, 0.0, 0.0, 0.0],
                          'timeout': 0.1}, gp_refit='inline')  # timeout: a node parameter outside the config
    assert config == ControllerConfig.table1('qgpmpc', horizon=5, Q=(1.0, 2.0, 0.0, 0.0, 0.0), gp_refit='inline')
    assert node_config({}) == ControllerConfig.experiment()
    with pytest.raises(ValueError, match='box_min'):
        node_config({'box_min': [0.1]})


def test_the_refit_worker_exits_when_its_process_is_killed(process_running):
    script = ('import os, time\n'
              'from gpmpc_ros.core import refit_pool\n'
              'if __name__ == "__main__":\n'
              '    print(refit_pool.refit_pool().submit(os.getpid).result(), flush=True)\n'
              '    time.sleep(60)\n')
    owner = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, text=True)
    worker = int(owner.stdout.readline())
    assert process_running(worker)
    owner.kill()  # SIGKILL: no shutdown of the pool
    owner.wait()
    deadline = time.monotonic() + 10.0
    while process_running(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not process_running(worker)
