"""Problem (54) as the iLQR sees it: one forward pass gives states, cost and derivatives."""
import time

import numpy as np
import pytest

from gpmpc_ros.analysis.benchmarks import O0_TABLE1
from gpmpc_ros.core import dmpc
from gpmpc_ros.core.adm import COMPLETE, PAPER, initial_state
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.costs import N_ADM
from gpmpc_ros.core.dmpc import DMPCProblem
from gpmpc_ros.core.ilqr import ILQRSettings, backward_pass, linear_direction, solve
from gpmpc_ros.core.kernels import AwakeCall
from gpmpc_ros.core.plant import Plant, PlantConfig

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


def _step(ctrl, o):
    """A backward pass at the warm start's trajectory: (problem, s0, S, k, K)."""
    problem, s0 = ctrl.problem(), initial_state(o)
    S, _, _, derivs = problem.rollout(s0, ctrl.warm_start, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)),
                                      np.zeros((M, 2, N_ADM)), 0.0, linearize=True)
    k, K, _, ok = backward_pass(*derivs, 1e-6, True, problem.free_states)
    assert ok
    return problem, s0, S, derivs, k, K


def test_the_linear_direction_is_the_trials_derivative_in_the_step_size(learned):
    ctrl, o = learned
    problem, s0, S, derivs, k, K = _step(ctrl, o)
    D = linear_direction(derivs[0], derivs[1], k, K)
    eps = 1e-4   # smaller steps are lost in the rounding of the GP's posterior
    trial = lambda alpha: problem.rollout(s0, ctrl.warm_start, S, k, K, alpha)[0]
    # what the barriers read: the mean, and the rows of L giving x_i's and y_i's std (v's and w's
    # variances sit at the GP's clipping of a rounding-level variance, where the trial is not smooth)
    read = np.r_[0:5, [5 + 5 * j + i for j in range(5) for i in range(2)]]
    np.testing.assert_allclose(((trial(eps) - trial(-eps)) / (2 * eps))[:, read], D[:, read], rtol=1e-4, atol=1e-9)


def test_a_step_crosses_a_kink_where_its_linear_trajectory_starts_a_barrier(learned):
    ctrl, o = learned
    problem, s0, S, derivs, k, K = _step(ctrl, o)
    D = np.zeros_like(S)
    alphas = np.array([1.0, 0.1, 0.01])
    assert not problem.crosses_kink(S, D, alphas).any()             # staying put crosses nothing
    gap = 0.38 - (S[5, 1] + 2.0 * np.linalg.norm(S[5, 5:].reshape(5, 5)[:, 1]))   # stage 5, top side
    assert gap > 0.0
    D[5, 1] = 2.0 * gap / 0.1                   # y_i reaches the top edge's ramp at alpha = 0.05
    assert problem.crosses_kink(S, D, alphas).tolist() == [True, True, False]
    D[5, 1] = -0.5 * S[5, 1]                    # away from it, halfway to the bottom at alpha = 1
    assert not problem.crosses_kink(S, D, alphas).any()
    D[0, 1] = 10.0                              # s_0 has no barrier (54)
    assert not problem.crosses_kink(S, D, alphas)[0]


def test_linearising_the_first_trial_clear_of_a_kink_changes_no_trial(learned, monkeypatch):
    """Where the derivatives are computed is not what is tried: the same trials, steps and plan."""
    ctrl, o = learned
    problem, s0 = ctrl.problem(), initial_state(o)
    settings = ILQRSettings(max_iterations=4, tolerance=0.0)
    results = []
    for predicted in (True, False):
        if not predicted:
            monkeypatch.setattr(type(problem), 'crosses_kink', None)
        results.append(solve(problem, s0, ctrl.warm_start, settings=settings, first_alpha=0))
    with_kinks, without = results
    assert with_kinks.accepted == without.accepted
    np.testing.assert_array_equal(with_kinks.U, without.U)
    assert with_kinks.cost == without.cost


def _shared_and_alone(problem, form=None):
    shared, alone = DMPCProblem.__new__(DMPCProblem), DMPCProblem.__new__(DMPCProblem)
    model = problem._model if form is None else problem._model[:6] + (form,)
    shared.__dict__.update(problem.__dict__, threads=2, _model=model)
    alone.__dict__.update(problem.__dict__, threads=1, _model=model)
    return shared, alone


@pytest.mark.parametrize('form', [PAPER, COMPLETE])
@pytest.mark.parametrize('linearize', [True, False])
@pytest.mark.parametrize('scale, alpha', [(0.0, 0.0), (0.1, 0.5), (0.3, 1.0), (1e60, 1.0)])
def test_a_pass_shared_with_a_second_thread_is_the_pass_alone(learned, scale, alpha, linearize, form):
    """The numbers do not depend on which thread computes them (1e60: a trial that diverges)."""
    ctrl, o = learned
    shared, alone = _shared_and_alone(ctrl.problem(), form)
    s0, U, rng = initial_state(o), ctrl.warm_start, np.random.default_rng(1)
    S_ref = alone.rollout(s0, U, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)), np.zeros((M, 2, N_ADM)), 0.0)[0]
    k, K = scale * rng.normal(size=(M, 2)), 0.1 * scale * rng.normal(size=(M, 2, N_ADM))
    for _ in range(3):   # the same again: no state is left behind by a shared pass
        S, U_new, cost, derivs = shared.rollout(s0, U, S_ref, k, K, alpha, linearize=linearize)
        S2, U_new2, cost2, derivs2 = alone.rollout(s0, U, S_ref, k, K, alpha, linearize=linearize)
        np.testing.assert_array_equal(S, S2)
        np.testing.assert_array_equal(U_new, U_new2)
        assert cost == cost2 or np.isnan(cost) and np.isnan(cost2)
        assert (derivs is None) == (derivs2 is None) == (not linearize)
        for a, b in zip(derivs or (), derivs2 or ()):
            np.testing.assert_array_equal(a, b)
    assert np.isnan(cost) == (scale > 1.0)


def test_a_forward_pass_that_raises_releases_its_assistant(learned, monkeypatch):
    ctrl, o = learned
    shared, _ = _shared_and_alone(ctrl.problem())
    calls = []

    class Recorded(AwakeCall):
        def __init__(self, *args):
            super().__init__(*args)
            calls.append(self)

    def fail(*args):
        time.sleep(0.01)     # the assistant is waiting for the first stage by now
        raise RuntimeError('forward pass failed')

    monkeypatch.setattr(dmpc, 'AwakeCall', Recorded)
    monkeypatch.setattr(dmpc, '_forward', fail)
    with pytest.raises(RuntimeError, match='forward pass failed'):
        shared.rollout(initial_state(o), ctrl.warm_start, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)),
                         np.zeros((M, 2, N_ADM)), 0.0, linearize=True)
    assert len(calls) == 1
    assert calls[0].result() == -1          # it saw that no stage would come, and computed none


@pytest.mark.parametrize('linearize', [True, False])
def test_an_assistant_that_fails_fails_the_pass_without_stalling_it(learned, monkeypatch, linearize):
    """The pass computes every output it is not helped with, and then raises the assistant's error."""
    ctrl, o = learned
    shared, _ = _shared_and_alone(ctrl.problem())

    def fail(*args):
        raise MemoryError('assistant failed')

    monkeypatch.setattr(dmpc, '_assist', fail)
    with pytest.raises(MemoryError, match='assistant failed'):
        shared.rollout(initial_state(o), ctrl.warm_start, np.zeros((M + 1, N_ADM)), np.zeros((M, 2)),
                       np.zeros((M, 2, N_ADM)), 0.0, linearize=linearize)


def test_solver_threads_change_no_number_of_a_closed_loop():
    plant_config = PlantConfig.table1()
    runs = []
    for threads in (1, 2):
        controller = Controller(ControllerConfig.table1('gpmpc', solver_threads=threads))
        plant = Plant(plant_config, O0_TABLE1)
        o, inputs = plant.observe(), []
        for _ in range(60):
            inputs.append(controller.step(o))
            o = plant.step(inputs[-1])
        runs.append(np.array(inputs))
    np.testing.assert_array_equal(*runs)
