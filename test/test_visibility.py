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
from gpmpc_ros.core.visibility import (CONVERGED, box_slack, filter_first_input, nearest_input, spread,
                                        viable_halfplanes)

CFG = ControllerConfig.table1('gpmpc')
BOX = dict(box_lo=np.array(CFG.box_min), box_hi=np.array(CFG.box_max), u_min=np.array(CFG.u_min),
           u_max=np.array(CFG.u_max))
# Inputs over the bounds, to search for a nearer admissible input than the filter's.
GRID = np.stack(np.meshgrid(np.linspace(-1.0, 1.0, 81), np.linspace(-0.5, 0.5, 81)), -1).reshape(-1, 2)
STATUSES = ('inside', 'moved', 'one-step', 'mean-inside', 'outside')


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
    s1, _, F_u = problem.predict_linearized(s0, u)
    np.testing.assert_array_equal(s1, problem.predict(s0, u))
    eps = 1e-4   # smaller steps are lost in the rounding of the GP's posterior
    fd = np.stack([(problem.predict(s0, u + eps * e) - problem.predict(s0, u - eps * e)) / (2 * eps)
                   for e in np.eye(2)], axis=1)
    # The filter uses the mean's rows; all of F_u is checked in test_adm.
    np.testing.assert_allclose(F_u[:N_STATE], fd[:N_STATE], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize('ahead', [False, True])
def test_an_input_whose_next_state_is_inside_is_kept(problem, ahead):
    s0 = initial_state(np.array([0.0, 0.2, 0.0, 0.0, 0.0]))
    u = np.array([0.3, 0.1])
    v, status = filter_first_input(problem, s0, u, quantile=CFG.quantile, **BOX, **({'u_next': u} if ahead else {}))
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
    # no grid input inside is nearer, up to the answer's tolerance: it is taken once it moves less
    # than CONVERGED, and a move of ~1 converges slowly (the left-edge case lands 0.004 beyond the optimum)
    assert np.linalg.norm(v - u) <= nearest + 5 * CONVERGED


@pytest.mark.parametrize('seed', range(6))
def test_viable_halfplanes_hold_the_first_inputs_from_which_a_second_keeps_s2_inside(seed):
    """Against a feasibility LP in u_1 for each of 300 first inputs."""
    rng = np.random.default_rng(seed)
    G0, G1 = rng.normal(size=(2, 2)) * 0.05, rng.normal(size=(2, 2)) * 0.05
    v, u_next = rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.5, 0.5, 2)
    lo, hi = np.array([-0.2, -0.1]), np.array([0.2, 0.15])
    mu2 = hi + rng.uniform(-0.03, 0.03, 2)            # near a corner, so that some u_0 fail
    A, b = viable_halfplanes(mu2, G0, G1, v, u_next, lo=lo, hi=hi, u_min=BOX['u_min'], u_max=BOX['u_max'])
    outcomes = set()
    for u0 in rng.uniform(BOX['u_min'], BOX['u_max'], (300, 2)):
        r = mu2 + G0 @ (u0 - v) - G1 @ u_next        # s_2 = r + G1 u_1
        lp = linprog(np.zeros(2), A_ub=np.vstack([G1, -G1]), b_ub=np.concatenate([hi - r, r - lo]),
                     bounds=list(zip(BOX['u_min'], BOX['u_max'])))
        margin = np.max(A @ u0 - b)
        if abs(margin) > 1e-9:                       # not on the set's edge, where the LP's tolerance decides
            assert (lp.status == 0) == (margin < 0.0)
            outcomes.add(margin < 0.0)
    assert outcomes == {True, False}


def test_the_filter_brakes_a_step_early_when_the_lag_would_carry_the_feature_out():
    """With a slow actuator (lag gain 0.2) driving up at the top edge, the plan's first input keeps s_1
    inside but from there no second input keeps s_2 inside: the filter then moves the first one."""
    problem = Controller(ControllerConfig.table1('tmpc', nominal_lag_gain=(0.2, 0.2))).problem()
    s0, u = initial_state(np.array([0.2, 0.349, 0.0, 0.6, 0.0])), np.array([1.0, 0.0])

    def best_second_step(u0):
        s1 = problem.predict(s0, u0)
        return max(box_slack(problem.predict(s1, g), box_lo=BOX['box_lo'], box_hi=BOX['box_hi'],
                             quantile=CFG.quantile).min() for g in GRID)

    assert _slack(problem, s0, u) >= 0.0 and best_second_step(u) < 0.0
    assert filter_first_input(problem, s0, u, quantile=CFG.quantile, **BOX)[1] == 'inside'   # one step only
    v, status = filter_first_input(problem, s0, u, quantile=CFG.quantile, u_next=u, **BOX)
    assert status == 'moved' and _slack(problem, s0, v) >= 0.0 and best_second_step(v) >= 0.0
    assert v[0] < u[0]                               # slower


def test_a_box_that_only_s2s_uncertainty_fills_keeps_the_first_step_inside(problem):
    """With the quantile set between the two, s_1's band fits the box and s_2's (wider) does not:
    no second input can keep s_2 inside, so the filter keeps to the one-step answer."""
    s0, u = initial_state(np.array([0.0, 0.19, 0.0, 0.0, 0.0])), np.array([0.1, 0.0])
    s1 = problem.predict(s0, u)
    sigma1, sigma2 = spread(s1, 1.0), spread(problem.predict(s1, u), 1.0)
    assert np.all(sigma2 > 1.1 * sigma1)
    quantile = 0.58 / np.sqrt(sigma1[0] * sigma2[0])        # half the box's width, over x_i's middle std
    one_step = filter_first_input(problem, s0, u, quantile=quantile, **BOX)
    v, status = filter_first_input(problem, s0, u, quantile=quantile, u_next=u, **BOX)
    assert one_step[1] in ('inside', 'moved') and status == 'one-step'
    np.testing.assert_array_equal(v, one_step[0])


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
    assert on.stats['visibility'] in STATUSES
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
    assert ctrl.stats['ahead'] and ctrl.stats['visibility'] in STATUSES
    if ctrl.stats['visibility'] in ('inside', 'moved'):
        margin = np.array(ctrl.stats['visibility_margin'])
        assert box_slack(ctrl.problem().predict(initial_state(o), u), box_lo=BOX['box_lo'] + margin,
                         box_hi=BOX['box_hi'] - margin, quantile=CFG.quantile).min() >= 0.0
