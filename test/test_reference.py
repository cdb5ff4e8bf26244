"""CasADi/IPOPT reference: the transcription is the iLQR's problem (54), and IPOPT solves it."""
import numpy as np
import pytest

pytest.importorskip('casadi', reason='CasADi is the bench extra (pip install -e .[bench])')

from gpmpc_ros.bench.reference import (
    KINK_MODEL_WIDTH, _nlp, _parameters, _step_function, compare, cost_ratio, ilqr_solve, record_states,
    record_transients, solve_reference)
from gpmpc_ros.analysis.paper_study import O0_TABLE1, start
from gpmpc_ros.core.adm import propagate
from gpmpc_ros.core.controller import PROPAGATIONS, ControllerConfig

N_GP, HORIZON = 8, 6


@pytest.fixture(scope='module', params=['paper', 'complete'])
def states(request):
    cfg = ControllerConfig.table1('gpmpc', noise_var=(1e-6,) * 5, process_noise_var=(1e-6,) * 5, gp_budget=N_GP,
                                  horizon=HORIZON, propagation=request.param)
    return record_states(steps=20, every=4, config=cfg, skip=N_GP)


def random_adm_state(rng):
    L = np.tril(rng.normal(scale=0.03, size=(5, 5)))
    L[np.diag_indices(5)] = np.abs(L[np.diag_indices(5)]) + 0.01
    return np.concatenate([[0.3, 0.15, 0.2, 0.1, -0.05] + rng.normal(scale=0.1, size=5), L.ravel(order='F')])


def test_recorded_states_hold_a_full_gp_and_the_warm_start(states):
    assert len(states) == 3
    for state in states:
        assert state.n_points == N_GP
        assert state.gp_arrays[1].shape == (5, N_GP, N_GP)
        assert state.warm_start.shape == (HORIZON, 2)
    assert np.any(states[-1].warm_start != 0.0)


def test_a_restart_records_a_transient_with_the_gp_kept():
    cfg = ControllerConfig.table1('gpmpc', gp_budget=N_GP, horizon=HORIZON)
    restarted, later = record_states(steps=N_GP + 7, every=5, config=cfg, skip=N_GP + 1, restart_at=N_GP + 1)
    np.testing.assert_array_equal(restarted.o, O0_TABLE1)          # back at o_0 ...
    np.testing.assert_array_equal(restarted.warm_start, 0.0)       # ... with the warm start forgotten
    assert restarted.n_points == later.n_points == N_GP            # and the GP kept
    assert np.linalg.norm(later.o[:2] - O0_TABLE1[:2]) > 1e-3      # moving again


def test_transients_are_spread_over_starts_in_turn():
    cfg = ControllerConfig.table1('gpmpc', gp_budget=N_GP, horizon=HORIZON)
    states = record_transients(count=5, starts=2, restart_at=N_GP + 1, skip=N_GP + 1, config=cfg)
    assert len(states) == 5                          # starts 0 and 1 give 3 and 2
    np.testing.assert_array_equal(states[0].o, start(0))
    np.testing.assert_array_equal(states[3].o, start(1))
    assert start(1)[0] != start(0)[0]
    assert all(s.n_points == N_GP for s in states)


@pytest.mark.parametrize('count, starts', [(0, 1), (3, 0), (3, 4)])
def test_transients_need_at_least_one_state_per_start(count, starts):
    with pytest.raises(ValueError, match='starts'):
        record_transients(count=count, starts=starts, restart_at=10, skip=10)


def test_step_matches_propagate(states):
    rng = np.random.default_rng(0)
    state = states[-1]
    cfg = state.config
    F = _step_function(cfg, state.n_points)
    for _ in range(5):
        s, u = random_adm_state(rng), rng.normal(scale=0.3, size=2)
        expected = propagate(s, u, cfg.T, cfg.y_c, np.eye(7), state.process_noise_var, state.gp_arrays, True,
                             PROPAGATIONS[cfg.propagation], False)[0]
        got = np.asarray(F(s, u, state.process_noise_var, *state.gp_arrays[:1], *state.gp_arrays[1],
                           *state.gp_arrays[2:])).ravel()
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_nlp_cost_matches_rollout(states):
    rng = np.random.default_rng(1)
    active = 0.0
    for state in states:
        cfg = state.config
        nlp, _ = _nlp(cfg, state.n_points, max_iter=200, tol=1e-8)
        F = _step_function(cfg, state.n_points)
        p = _parameters(state)
        U = state.warm_start + rng.normal(scale=0.5, size=(HORIZON, 2))
        S = [p[:30]]
        for u in U:
            S.append(np.asarray(F(S[-1], u, state.process_noise_var, state.gp_arrays[0], *state.gp_arrays[1],
                                  *state.gp_arrays[2:])).ravel())
        S = np.array(S[1:])
        slack = np.maximum(np.asarray(nlp.barrier_args.map(HORIZON)(S.T)), 0.0)
        active += slack.sum()
        x = np.concatenate([U.ravel(), S.ravel(), slack.ravel(order='F')])
        f = float(nlp.solver.get_function('nlp_f')(x, p))
        assert f == pytest.approx(state.cost(U), rel=0, abs=1e-9)
    assert active > 0.0     # some random sequence leaves the tightened box: the barrier is exercised


def test_ipopt_improves_on_the_warm_start(states):
    for state in states:
        ref = solve_reference(state)
        assert ref.status == 'Solve_Succeeded'
        assert ref.U.shape == (HORIZON, 2)
        assert ref.cost <= state.cost(state.warm_start) + 1e-12


def test_input_bounds_keep_ipopts_plan_executable(states):
    for state in states:
        cfg = state.config
        free, bounded = solve_reference(state), solve_reference(state, input_bounds=True)
        assert bounded.status == 'Solve_Succeeded'
        assert np.all(bounded.U >= np.asarray(cfg.u_min) - 1e-8) and np.all(bounded.U <= np.asarray(cfg.u_max) + 1e-8)
        # a feasible set that holds the (saturated) warm start but is smaller than (54)'s; an interior
        # point stops ~1e-7 inside a bound, so a warm start on the bounds can come out 1e-9 dearer
        assert free.cost - 1e-9 <= bounded.cost <= state.cost(state.warm_start) + 1e-6


def test_converged_ilqr_reaches_ipopt_cost(states):
    # The first state starts at the box edge, where the iLQR stalls on the barrier's kink (see
    # docs/reference_solver.md); from the later ones 100 iterations end within 3 % (states of the
    # Gauss-Newton closed loop) to 9 % (of the exact-curvature one) above IPOPT's cost: a local method on
    # a non-convex problem. Never below it: IPOPT solves the same problem.
    for state in states[1:]:
        ref = solve_reference(state)
        _, cost, _ = ilqr_solve(state, iterations=100)
        assert 0.99 <= cost_ratio(cost, ref.cost, state.config) <= 1.10


def test_a_softplus_model_of_the_barrier_kink_lets_the_ilqr_reach_ipopt_cost(states):
    """IPOPT's solutions sit on the ramp's kink; with curvature there the iLQR gets to them (within 1 %
    measured, 1.0-1.0089), from every state, the box-edge one included. The cost is still (54)'s."""
    for state in states:
        ref = solve_reference(state)
        _, cost, _ = ilqr_solve(state, iterations=100, barrier_model_width=KINK_MODEL_WIDTH)
        assert 0.99 <= cost_ratio(cost, ref.cost, state.config) <= 1.02


def test_compare_reports_both_solvers(states):
    lines = []
    report = compare(states, progress=lines.append)
    assert [line.split(':')[0] for line in lines] == [f'state {i + 1}/{len(states)}' for i in range(len(states))]
    assert report['states'] == len(states) and report['ipopt_failures'] == 0
    assert report['gp_points'] == [N_GP]
    assert report['cost_ratio'] >= 0.99          # two iLQR iterations do not beat IPOPT's optimum
    converged = report['converged_cost_ratio']
    assert set(converged) == {'ramp', f'softplus_model_{KINK_MODEL_WIDTH:g}'}
    assert converged[f'softplus_model_{KINK_MODEL_WIDTH:g}'] <= converged['ramp'] <= report['cost_ratio'] + 1e-9
    assert report['warm_start_cost_ratio'] >= report['cost_ratio'] - 1e-9   # the iterations only descend
    # these are states of the first approach, whose optimum of (54) drives the inputs past their bounds
    assert 0.3 <= report['ipopt_inputs_beyond_bounds'] <= 1.0     # measured 0.64 in both propagations
    bounded = report['input_bounded']
    assert bounded['ipopt_failures'] == 0
    assert bounded['cost_ratio'] >= 0.99          # nor does the executed plan beat the bounded optimum,
    assert bounded['cost_ratio'] <= bounded['warm_start_cost_ratio'] + 1e-9   # nor cost more than its start
    assert bounded['cost_ratio_max'] >= bounded['cost_ratio']
    assert 0.99 <= report['cost_ratio_median'] <= report['cost_ratio_max'] == max(report['cost_ratios'])
    assert len(report['cost_ratios']) == len(states)
    for key in ('step_ms', 'ilqr_step_ms'):
        assert 0.0 < report[key]['median'] <= report[key]['p95']
    assert 0.0 < bounded['step_ms']['median'] <= bounded['step_ms']['p95']
