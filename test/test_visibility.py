"""The visibility filter: the first input nearest the plan's whose predicted next state is in the box."""
import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from gpmpc_ros.analysis.paper_study import O0_TABLE1
from gpmpc_ros.core.adm import initial_state
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.costs import N_ADM
from gpmpc_ros.core.nominal import N_STATE
from gpmpc_ros.core.plant import Plant, PlantConfig
from gpmpc_ros.core.visibility import box_slack, filter_first_input, nearest_input

CFG = ControllerConfig.table1('gpmpc')
BOX = dict(box_lo=np.array(CFG.box_min), box_hi=np.array(CFG.box_max), u_min=np.array(CFG.u_min),
           u_max=np.array(CFG.u_max))
# Inputs over the bounds, to search for a nearer admissible input than the filter's.
GRID = np.stack(np.meshgrid(np.linspace(-1.0, 1.0, 81), np.linspace(-0.5, 0.5, 81)), -1).reshape(-1, 2)


@pytest.fixture(scope='module')
def problem(learned):
    """Problem (54) of a GPMPC controller 15 steps into Table 1 (its GP holding data)."""
    return learned[0].problem()


def _slack(problem, s0, u, quantile=CFG.quantile):
    return box_slack(problem.predict(s0, u), box_lo=BOX['box_lo'], box_hi=BOX['box_hi'], quantile=quantile).min()


@pytest.mark.parametrize('seed', range(12))
def test_nearest_input_is_the_projection_a_general_solver_finds(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 2))
    b = rng.normal(size=6) + 1.0
    u = 3.0 * rng.normal(size=2)
    v = nearest_input(u, A, b)
    start = linprog(np.zeros(2), A_ub=A, b_ub=b, bounds=[(None, None)] * 2, method='highs')
    if not start.success:                  # the set is empty
        assert v is None
        return
    ref = minimize(lambda x: np.sum((x - u) ** 2), start.x, jac=lambda x: 2 * (x - u), method='SLSQP',
                   constraints=[{'type': 'ineq', 'fun': lambda x: b - A @ x, 'jac': lambda x: -A}],
                   options={'ftol': 1e-14, 'maxiter': 500})
    assert ref.success
    np.testing.assert_allclose(v, ref.x, atol=1e-6)


def test_nearest_input_keeps_an_admissible_input_and_reports_an_empty_set():
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    u = np.array([0.2, 0.3])
    assert nearest_input(u, A, np.array([1.0, 1.0])) is u
    assert nearest_input(u, A, np.array([-1.0, -1.0])) is None       # x <= -1 and x >= 1


def test_box_slack_tightens_by_the_quantile_of_the_std():
    s = np.zeros(N_ADM)
    s[:2] = (0.5, 0.1)
    s[N_STATE + 0] = 0.01        # L[0, 0]: std of x_i
    s[N_STATE + 1] = 0.02        # L[1, 0]: x_i and y_i correlated, std of y_i 0.02
    slack = box_slack(s, box_lo=np.array([-0.58, 0.0]), box_hi=np.array([0.58, 0.38]), quantile=2.0)
    np.testing.assert_allclose(slack, [0.58 - 0.52, 0.38 - 0.14, 0.48 + 0.58, 0.06], atol=1e-12)


def test_predict_linearized_gives_the_prediction_and_its_input_jacobian(problem):
    s0 = initial_state(np.array([0.3, 0.2, 0.1, 0.2, -0.1]))
    u = np.array([0.4, -0.2])
    s1, F_u = problem.predict_linearized(s0, u)
    np.testing.assert_array_equal(s1, problem.predict(s0, u))
    eps = 1e-4   # smaller steps are lost in the rounding of the GP's posterior
    fd = np.stack([(problem.predict(s0, u + eps * e) - problem.predict(s0, u - eps * e)) / (2 * eps)
                   for e in np.eye(2)], axis=1)
    # The filter uses the mean's rows; all of F_u is checked in test_adm.
    np.testing.assert_allclose(F_u[:N_STATE], fd[:N_STATE], rtol=1e-6, atol=1e-7)


def test_an_input_whose_next_state_is_inside_is_kept(problem):
    s0 = initial_state(np.array([0.0, 0.2, 0.0, 0.0, 0.0]))
    u = np.array([0.3, 0.1])
    v, status = filter_first_input(problem, s0, u, quantile=CFG.quantile, **BOX)
    assert status == 'inside' and v is u


@pytest.mark.parametrize('o, u', [
    ((0.575, 0.2, 0.0, 0.0, -0.5), (0.0, -0.5)),     # turning the point out through the right edge
    ((-0.575, 0.3, 0.0, 0.0, 0.5), (0.5, 0.5)),      # out through the left edge
    ((0.2, 0.375, 0.0, 0.8, 0.0), (1.0, 0.0)),       # driving it up through the top
])
def test_an_input_that_leaves_the_box_moves_to_the_nearest_one_that_does_not(problem, o, u):
    s0, u = initial_state(np.array(o)), np.array(u)
    assert _slack(problem, s0, u) < 0.0
    v, status = filter_first_input(problem, s0, u, quantile=CFG.quantile, **BOX)
    assert status == 'moved'
    assert _slack(problem, s0, v) >= 0.0
    assert np.all(v >= BOX['u_min']) and np.all(v <= BOX['u_max'])
    inside = [g for g in GRID if _slack(problem, s0, g) >= 0.0]
    nearest = min(np.linalg.norm(g - u) for g in inside)
    assert np.linalg.norm(v - u) <= nearest + 1e-9     # no grid input inside is nearer


def test_with_no_input_inside_the_filter_keeps_the_plans_input(problem):
    s0 = initial_state(np.array([0.70, 0.2, 0.0, 0.0, -0.5]))   # already outside, swinging further out
    u = np.array([0.0, -0.5])
    assert max(_slack(problem, s0, g, 0.0) for g in GRID) < 0.0
    v, status = filter_first_input(problem, s0, u, quantile=CFG.quantile, **BOX)
    assert status == 'outside' and v is u


def test_a_box_too_tight_for_the_uncertainty_falls_back_to_the_mean(problem):
    s0 = initial_state(np.array([0.0, 0.2, 0.0, 0.0, 0.0]))
    u = np.array([0.3, 0.1])
    v, status = filter_first_input(problem, s0, u, quantile=1e6, **BOX)
    assert status == 'mean-inside' and v is u


def test_the_controller_reports_the_filter_and_can_turn_it_off():
    o = np.array(O0_TABLE1, float)
    on, off = Controller(CFG), Controller(ControllerConfig.table1('gpmpc', visibility_filter=False))
    on.step(o)
    off.step(o)
    assert on.stats['visibility'] in ('inside', 'moved', 'mean-inside', 'outside')
    assert off.stats['visibility'] == 'off'


def test_the_filtered_prediction_is_that_of_the_applied_input():
    """The controller's prediction is the trajectory of the inputs it applies, the filtered first one
    included."""
    ctrl = Controller(CFG)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(5):
        u = ctrl.step(o)
        np.testing.assert_array_equal(ctrl.prediction.inputs[0], u)
        S, _ = ctrl.problem().trajectory(initial_state(o), ctrl.prediction.inputs)
        np.testing.assert_allclose(ctrl.prediction.mean, S[:, :N_STATE], atol=1e-12)
        o = plant.step(u)


def test_visibility_filter_must_be_a_bool():
    with pytest.raises(ValueError, match='visibility_filter'):
        ControllerConfig.table1('gpmpc', visibility_filter='yes')


@pytest.mark.parametrize('window', [0, 5, 30])
def test_the_margin_is_the_largest_recent_prediction_error_of_the_applied_inputs(window):
    """The margin is the model's error on each transition before the GP learns it: the measured x_i, y_i
    against the mean the controller predicted for the input it applied."""
    ctrl = Controller(ControllerConfig.table1('gpmpc', filter_error_window=window))
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    errors = []
    for _ in range(40):
        u = ctrl.step(o)
        expected = np.max(errors[-window:], axis=0) if window and errors else np.zeros(2)
        np.testing.assert_allclose(ctrl.stats['visibility_margin'], expected, atol=1e-12)
        predicted = ctrl.prediction.mean[1, :2].copy()
        o = plant.step(u)
        errors.append(np.abs(o[:2] - predicted))
    ctrl.reset(keep_gp=True)
    ctrl.step(o)
    assert ctrl.stats['visibility_margin'] == [0.0, 0.0]      # a new run starts its own margin


def test_errors_wider_than_the_box_leave_the_plans_input():
    """A glitch (here a transition 0.7 off the model) makes the margin wider than the box: the
    filter then keeps the plan's input rather than steer for an empty box."""
    ctrl = Controller(CFG)
    o = np.array(O0_TABLE1, float)
    ctrl.step(o)
    ctrl.step(o + np.array([0.7, 0.0, 0.0, 0.0, 0.0]))
    assert ctrl.stats['visibility_margin'][0] > 0.58
    assert ctrl.stats['visibility'] == 'outside'


def test_an_input_answered_by_feedback_goes_through_the_filter_too(table1_controller):
    """`act` (solve_ahead) answers from a prepared solution; its input is filtered like a step's."""
    ctrl, _ = table1_controller(20)
    ctrl.prepare()
    ctrl.stats.pop('visibility')
    o = ctrl.prepared.o                      # exactly where the model predicted: answered by feedback
    u = ctrl.act(o)
    assert ctrl.stats['ahead'] and ctrl.stats['visibility'] in ('inside', 'moved', 'mean-inside', 'outside')
    if ctrl.stats['visibility'] in ('inside', 'moved'):
        margin = np.array(ctrl.stats['visibility_margin'])
        assert box_slack(ctrl.problem().predict(initial_state(o), u), box_lo=BOX['box_lo'] + margin,
                         box_hi=BOX['box_hi'] - margin, quantile=CFG.quantile).min() >= 0.0
