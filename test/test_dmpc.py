"""Problem (54) as the iLQR sees it: one forward pass gives states, cost and derivatives."""
import numpy as np
import pytest

from gpmpc_ros.analysis.paper_study import O0_TABLE1
from gpmpc_ros.core.adm import initial_state
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.costs import N_ADM
from gpmpc_ros.core.plant import Plant, PlantConfig

M = 20


@pytest.fixture(scope='module')
def learned():
    """A GPMPC controller 15 steps into Table 1, its GP holding data, and the state it is at."""
    ctrl = Controller(ControllerConfig.table1('gpmpc'))
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    for _ in range(15):
        o = plant.step(ctrl.step(o))
    return ctrl, o


def test_a_trial_linearises_where_a_rollout_of_its_inputs_would(learned):
    ctrl, o = learned
    problem, s0 = ctrl.problem(), initial_state(o)
    rng = np.random.default_rng(0)
    U = ctrl.warm_start
    S_ref = problem.rollout(s0, U, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)), np.zeros((M, 2, N_ADM)), 0.0)[0]
    k, K = 0.1 * rng.normal(size=(M, 2)), 0.01 * rng.normal(size=(M, 2, N_ADM))
    S, U_new, cost, derivs = problem.rollout(s0, U, S_ref, k, K, 0.5, linearize=True)
    S2, _, cost2, derivs2 = problem.rollout(s0, U_new, S, np.zeros((M, 2)), np.zeros((M, 2, N_ADM)), 0.0,
                                            linearize=True)
    np.testing.assert_array_equal(S2, S)
    assert cost2 == cost
    for a, b in zip(derivs, derivs2):
        np.testing.assert_array_equal(a, b)
    assert problem.rollout(s0, U, S_ref, k, K, 0.5)[3] is None          # not asked for: none computed


def test_a_diverging_trial_costs_nan_instead_of_raising(learned):
    ctrl, o = learned
    problem, s0 = ctrl.problem(), initial_state(o)
    huge = np.full((M, 2), 1e60)
    for linearize in (False, True):
        S, _, cost, _ = problem.rollout(s0, ctrl.warm_start, np.zeros((M + 1, N_ADM)), huge,
                                        np.zeros((M, 2, N_ADM)), 1.0, linearize=linearize)
        assert np.isnan(cost) and np.isnan(S[-1]).all()
