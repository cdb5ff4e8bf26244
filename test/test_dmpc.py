"""Problem (54) as the iLQR sees it: one forward pass gives states, cost and derivatives."""
import numpy as np
import pytest

from gpmpc_ros.core.adm import initial_state
from gpmpc_ros.core.costs import N_ADM
from gpmpc_ros.core.ilqr import backward_pass

M = 20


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


@pytest.mark.parametrize('state_reg', [True, False])
def test_the_backward_pass_on_the_free_states_gives_the_full_recursions_gains(learned, state_reg):
    """The 10 structural zeros of vec(L) have zero rows in every F_s and F_u, so leaving them out of
    the recursion changes neither the feed-forward nor the feedback on the states that move."""
    ctrl, o = learned
    problem, s0 = ctrl.problem(), initial_state(o)
    derivs = problem.rollout(s0, ctrl.warm_start, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)),
                             np.zeros((M, 2, N_ADM)), 0.0, linearize=True)[3]
    F_s, F_u = derivs[:2]
    fixed = np.setdiff1d(np.arange(N_ADM), problem.free_states)
    assert len(fixed) == 10 and np.abs(F_s[:, fixed]).max() == 0.0 and np.abs(F_u[:, fixed]).max() == 0.0
    assert np.abs(F_s[:, :, fixed]).max() == 0.0
    full = backward_pass(*derivs, 1e-3, state_reg, np.arange(N_ADM))
    free = backward_pass(*derivs, 1e-3, state_reg, problem.free_states)
    assert full[3] and free[3]
    np.testing.assert_allclose(free[0], full[0], rtol=1e-9, atol=1e-12)                 # k
    np.testing.assert_allclose(free[1], full[1], rtol=1e-9, atol=1e-9 * np.abs(full[1]).max())   # K
    np.testing.assert_allclose(free[2], full[2], rtol=1e-9)                               # dV
    assert np.abs(free[1][:, :, fixed]).max() == 0.0
