"""Reference solver: the DMPC problem (54) transcribed into CasADi and solved by IPOPT.

The transcription is the same problem the iLQR solves (`gpmpc_ros.core.dmpc.DMPCProblem`): the
30-dimensional ADM (eqs. 33-42) with the same GP arrays, propagation form, costs (43)-(44),
visibility barriers (48) on s_1..s_M, weights and horizon, started from the controller's warm start.

Multiple shooting: the decision variables are the inputs U (M, 2), the ADM states s_1..s_M and four
barrier slacks per predicted state; the dynamics s_{t+1} = F(s_t, u_t) are equality constraints.
Single shooting would give IPOPT a dense 40x40 Hessian through a 20-step chain; multiple shooting
keeps every derivative stage-local, and Sigma' = J Sigma J^T + diag(var + noise) stays positive
definite even where the iterate's s_t are not yet consistent, so the Cholesky (42) is always defined.
Each ReLU b max(0, g) of (48) becomes b t with t >= 0, t >= g: the same optimum, smooth functions.

The GP arrays and s_0 enter as NLP parameters, so one built NLP serves every state with the same
number N of GP points and the same configuration (`_nlp` caches it). The step function declares
them non-differentiable (`is_diff_in`): otherwise every Hessian direction carries an N x N adjoint
per W_i and stage (3.5x slower at N = 20; at N = 200 the first solve had not ended after 2 min
and 3.6 GB).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from ..analysis.benchmarks import summary_ms
from ..analysis.paper_study import O0_TABLE1, start
from ..core.adm import COMPLETE, VARIANCE_FLOOR, initial_state
from ..core.controller import PROPAGATIONS, Controller, ControllerConfig
from ..core.costs import N_ADM, N_BOX
from ..core.dmpc import DMPCProblem
from ..core.ilqr import ILQRSettings, solve
from ..core.nominal import N_FEATURE, N_INPUT, N_STATE
from ..core.plant import Plant, PlantConfig

N_SLACK = 2 * N_BOX                     # upper and lower side of x_i and y_i (48)
# IPOPT's solutions ride the ramp's kink (max(0, g) with g = 0 at 4-11 stages of 20, measured); the iLQR's
# quadratic model has no curvature there and stalls short of them, unless given a softplus model.
CONVERGED_ITERATIONS = 100
KINK_MODEL_WIDTH = 1e-3                 # [-] softplus width of the barrier model in converged_cost_ratio


@dataclass(frozen=True)
class RecordedState:
    """What one control step of the closed loop solves: measurement, warm start and the GP."""

    o: np.ndarray                  # (5,) measured o_k
    warm_start: np.ndarray         # (M, 2) shifted previous solution
    gp_arrays: tuple               # valid blocks of ResidualGP.kernel_arrays(): Z (N,7), W (5,N,N), alpha (5,N), ...
    process_noise_var: np.ndarray  # (5,) Sigma_eps of eq. (39)
    config: ControllerConfig

    @property
    def n_points(self) -> int:
        """Number N of GP training points."""
        return self.gp_arrays[0].shape[0]

    def problem(self) -> DMPCProblem:
        """The DMPC problem (54) the controller posed at this step."""
        cfg = self.config
        return DMPCProblem(T=cfg.T, y_c=cfg.y_c, noise_var=self.process_noise_var, weights=cfg.weights(),
                           gp_arrays=self.gp_arrays, use_gp=True, form=PROPAGATIONS[cfg.propagation],
                           threads=cfg.solver_threads)

    def rollout(self, U: np.ndarray) -> tuple[np.ndarray, float]:
        """ADM trajectory (M+1, 30) and cost (54a) of U, by the iLQR's own rollout (no feedback, alpha 0)."""
        return self.problem().trajectory(initial_state(self.o), U)

    def cost(self, U: np.ndarray) -> float:
        """Cost (54a) of the input sequence U (see `rollout`)."""
        return self.rollout(U)[1]


@dataclass(frozen=True)
class ReferenceSolution:
    """IPOPT's optimum of one recorded state."""

    U: np.ndarray        # (M, 2) optimal inputs (unsaturated, as the iLQR's)
    cost: float          # cost (54a) of U by `RecordedState.cost`
    solve_ms: float      # [ms] wall time of the IPOPT call alone
    build_ms: float      # [ms] time to build the NLP; 0 when it came from the cache
    iterations: int      # IPOPT iterations
    status: str          # IPOPT's return status


def record_states(*, steps: int, every: int, config: ControllerConfig | None = None, seed: int = 0,
                  o0: np.ndarray = O0_TABLE1, skip: int = 0, restart_at: int | None = None) -> list[RecordedState]:
    """Run GPMPC on the Table 1 plant and snapshot the problem of every `every`-th step from `skip` on.

    Args:
        steps: closed-loop steps to run.
        every: snapshot period in steps (>= 1).
        config: controller configuration (default: Table 1 GPMPC with GP noise 1e-6).
        seed: plant noise stream.
        o0: initial state, at the start and at the restart (default Table 1's).
        skip: first step that may be snapshot (e.g. once the GP holds its full budget).
        restart_at: step at which the plant starts again from o_0 and the controller forgets its warm
            start, keeping its GP: snapshots after it are of a transient with the GP learned, where
            the loop would otherwise be at rest once the GP is full.
    """
    if steps < 1 or every < 1 or skip < 0:
        raise ValueError(f'record_states: need steps >= 1, every >= 1, skip >= 0; got {steps}, {every}, {skip}')
    config = config or ControllerConfig.table1('gpmpc', noise_var=(1e-6,) * N_STATE)
    if config.kind == 'tmpc':
        raise ValueError("config.kind: the reference solves the GP problem; 'tmpc' has none")
    ctrl = Controller(config)
    states = []
    for k in range(steps):
        if k in (0, restart_at):     # the start, and the restart with the GP kept
            plant = Plant(PlantConfig.table1(), o0, seed=seed)
            ctrl.reset(keep_gp=True)
            o = plant.observe()
        warm_start = ctrl.warm_start
        u = ctrl.step(o)
        if k >= skip and (k - skip) % every == 0:
            # step learns the last transition before it solves: the GP after step is the one it used
            states.append(RecordedState(o=o.copy(), warm_start=warm_start, gp_arrays=_valid_blocks(ctrl),
                                        process_noise_var=np.asarray(config.process_noise_var, float),
                                        config=config))
        o = plant.step(u)
    return states


def record_transients(*, count: int, starts: int, restart_at: int, skip: int, every: int = 5,
                      config: ControllerConfig | None = None) -> list[RecordedState]:
    """`count` states of second approaches (`record_states` with `restart_at`) spread over `starts`
    Table 1 starts 1e-6 apart (`paper_study.start`): start i gives states i, i + starts, ...; config as
    for `record_states`.

    One chaotic approach decides where all its states lie (near the box's corner or not), and the
    mean cost ratio over one approach moved from 1.41 to 8.65 between stops whose solver gave the same
    costs on the same states; several approaches sample more of them.
    """
    if count < 1 or not 1 <= starts <= count:
        raise ValueError(f'record_transients: need 1 <= starts <= count, got starts {starts}, count {count}')
    states = []
    for i in range(starts):
        n = len(range(i, count, starts))
        states += record_states(steps=skip + every * n, every=every, config=config, seed=i, o0=start(i),
                                skip=skip, restart_at=restart_at)
    return states


def _valid_blocks(ctrl: Controller) -> tuple:
    Z, W, alpha, inv_sq_ell, sf2 = ctrl.gp.kernel_arrays()
    n = Z.shape[0]
    return (Z.copy(), np.ascontiguousarray(W[:, :n, :n]), np.ascontiguousarray(alpha[:, :n]),
            inv_sq_ell.copy(), sf2.copy())


# --- the CasADi model ---------------------------------------------------------------------------

def _cholesky(S):
    """Lower Cholesky factor of a 5x5 symmetric S, written out so it is the factor numpy returns (42)."""
    L = [[0] * N_STATE for _ in range(N_STATE)]
    for j in range(N_STATE):
        L[j][j] = ca.sqrt(S[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, N_STATE):
            L[i][j] = (S[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return ca.blockcat(L)


def _nominal(mu, u, T: float, y_c: float):
    """m(o, u) of eq. (11)."""
    x, y, v, w = mu[0], mu[1], u[0], u[1]
    return ca.vertcat(x + T * (x * y / y_c * v - (1 + x * x) * w), y + T * (y * y / y_c * v - x * y * w),
                      mu[2] + T * w, v, w)


def _unpack(s):
    """(mu (5,), L (5,5)) of an ADM state; vec(L) is column-major, as CasADi's reshape."""
    return s[:N_STATE], ca.reshape(s[N_STATE:], N_STATE, N_STATE)


def _gp_symbols(n: int) -> tuple:
    """Symbols of the GP arrays: Z (n,7), W_i (n,n) x 5, alpha (5,n), inv_sq_ell (5,7), sf2 (5,)."""
    return (ca.MX.sym('Z', n, N_FEATURE), [ca.MX.sym(f'W{i}', n, n) for i in range(N_STATE)],
            ca.MX.sym('alpha', N_STATE, n), ca.MX.sym('inv_sq_ell', N_STATE, N_FEATURE), ca.MX.sym('sf2', N_STATE))


def _posterior(z, gp: tuple):
    """GP mean (21) and latent variance (22), clipped at 0 as `gp.posterior`, of all outputs at z."""
    Z, W, alpha, inv_sq_ell, sf2 = gp
    n = Z.shape[0]
    diff_sq = (Z - ca.repmat(z.T, n, 1)) ** 2                               # (n, 7)
    K = ca.exp(-0.5 * ca.mtimes(diff_sq, inv_sq_ell.T)) * ca.repmat(sf2.T, n, 1)   # (n, 5), eq. (17)
    mean = ca.sum1(alpha.T * K).T
    var = ca.vertcat(*[ca.fmax(sf2[i] - ca.sumsqr(ca.mtimes(W[i], K[:, i])), 0) for i in range(N_STATE)])
    return mean, var


def _step_function(cfg: ControllerConfig, n: int) -> ca.Function:
    """F(s, u, noise, Z, W_0..W_4, alpha, inv_sq_ell, sf2) -> s' of eqs. (34), (39), (42), N = n GP points."""
    s, u, noise = ca.MX.sym('s', N_ADM), ca.MX.sym('u', N_INPUT), ca.MX.sym('noise', N_STATE)
    gp = _gp_symbols(n)
    mu, L = _unpack(s)
    mean, var = _posterior(ca.vertcat(mu, u), gp)
    mu_next = _nominal(mu, u, cfg.T, cfg.y_c) + mean
    propagated = mu_next if PROPAGATIONS[cfg.propagation] == COMPLETE else _nominal(mu, u, cfg.T, cfg.y_c)
    J = ca.jacobian(propagated, s)[:, :N_STATE]     # MX differentiates w.r.t. whole symbols only
    JL = ca.mtimes(J, L)
    L_next = _cholesky(ca.mtimes(JL, JL.T) + ca.diag(var + noise + VARIANCE_FLOOR))
    Z, W, alpha, inv_sq_ell, sf2 = gp
    inputs = [s, u, noise, Z, *W, alpha, inv_sq_ell, sf2]
    # only s and u are decision variables: no derivative seeds for the N^2 entries of each W_i
    return ca.Function('F', inputs, [ca.vertcat(mu_next, ca.vec(L_next))],
                       {'is_diff_in': [True, True] + [False] * (len(inputs) - 2)})


def _costs(cfg: ControllerConfig):
    """Stage cost (43), terminal cost (44) and the barrier arguments g of (48), as SX functions."""
    w = cfg.weights()
    s, u = ca.SX.sym('s', N_ADM), ca.SX.sym('u', N_INPUT)
    mu, L = _unpack(s)
    e = mu - w.o_star
    Q, R = ca.DM(w.Q), ca.DM(w.R)
    stage = ca.bilin(Q, e) + ca.sum2(ca.sum1(L * ca.mtimes(Q, L))) + ca.bilin(R, u)
    d2 = ca.bilin(Q, e)
    g = ca.mtimes(Q, e)
    c = d2 + w.alpha
    B = (w.eta + w.lam / c) * Q - 2 * w.lam / c ** 2 * ca.mtimes(g, g.T)           # eq. (32)
    terminal = w.eta * d2 + w.lam * ca.log(c) + ca.sum2(ca.sum1(L * ca.mtimes(B, L)))
    sd = w.quantile * ca.sqrt(ca.sum2(L[:N_BOX, :] ** 2))                          # erratum 6
    barrier_args = ca.vertcat(mu[:N_BOX] + sd - w.box_hi, w.box_lo - mu[:N_BOX] + sd)
    weights = np.concatenate([np.full(N_BOX, w.b_hi), np.full(N_BOX, w.b_lo)])
    return (ca.Function('l', [s, u], [stage]), ca.Function('l_f', [s], [terminal]),
            ca.Function('g', [s], [barrier_args]), weights)


@dataclass(frozen=True)
class _NLP:
    solver: ca.Function
    barrier_args: ca.Function    # g(s) of (48), to start the slacks feasibly
    build_ms: float


_CACHE: dict[tuple, _NLP] = {}


def _nlp(cfg: ControllerConfig, n: int, *, max_iter: int, tol: float) -> tuple[_NLP, bool]:
    """The multiple-shooting NLP of problem (54) for N = n GP points, and whether it was built now."""
    key = (cfg, n, max_iter, tol)
    if key in _CACHE:
        return _CACHE[key], False
    t0 = time.perf_counter()
    M = cfg.horizon
    F = _step_function(cfg, n).map(M)
    stage, terminal, barrier_args, b = _costs(cfg)
    U = ca.MX.sym('U', N_INPUT, M)
    S = ca.MX.sym('S', N_ADM, M)                 # s_1 .. s_M
    slack = ca.MX.sym('t', N_SLACK, M)
    s0, noise = ca.MX.sym('s0', N_ADM), ca.MX.sym('noise', N_STATE)
    Z, W, alpha, inv_sq_ell, sf2 = _gp_symbols(n)
    S_prev = ca.horzcat(s0, S[:, :-1])
    defects = S - F(S_prev, U, noise, Z, *W, alpha, inv_sq_ell, sf2)
    cost = ca.sum2(stage.map(M)(S_prev, U)) + terminal(S[:, -1]) + ca.sum2(ca.mtimes(ca.DM(b).T, slack))
    slack_gap = slack - barrier_args.map(M)(S)  # >= 0 with t >= 0: b t = b max(0, g) at the optimum (48)
    params = ca.vertcat(s0, noise, *[ca.vec(a) for a in (Z, *W, alpha, inv_sq_ell, sf2)])
    nlp = {'x': ca.vertcat(ca.vec(U), ca.vec(S), ca.vec(slack)), 'p': params, 'f': cost,
           'g': ca.vertcat(ca.vec(defects), ca.vec(slack_gap))}
    solver = ca.nlpsol('dmpc', 'ipopt', nlp, {'print_time': False, 'ipopt.print_level': 0, 'ipopt.sb': 'yes',
                                               'ipopt.max_iter': max_iter, 'ipopt.tol': tol})
    built = _NLP(solver=solver, barrier_args=barrier_args, build_ms=1e3 * (time.perf_counter() - t0))
    _CACHE[key] = built
    return built, True


def _parameters(state: RecordedState) -> np.ndarray:
    """The NLP parameter vector: s_0, Sigma_eps and the GP arrays, each column-major as `ca.vec`."""
    Z, W, alpha, inv_sq_ell, sf2 = state.gp_arrays
    arrays = (Z, *W, alpha, inv_sq_ell, sf2)
    return np.concatenate([initial_state(state.o), state.process_noise_var]
                          + [np.ravel(a, order='F') for a in arrays])


def solve_reference(state: RecordedState, *, max_iter: int = 200, tol: float = 1e-8,
                    input_bounds: bool = False) -> ReferenceSolution:
    """Solve the recorded step's problem (54) with IPOPT from its warm start.

    Args:
        state: a recorded control step.
        max_iter: IPOPT iteration limit.
        tol: IPOPT convergence tolerance.
        input_bounds: also impose u_min <= u_t <= u_max, the hard form of (46c)-(46d), which (54)
            drops (b_3 = b_4 = 0) because the controller saturates afterwards: the best plan the
            robot can actually execute. The warm start is saturated, so it is feasible.
    """
    cfg = state.config
    M = cfg.horizon
    nlp, built = _nlp(cfg, state.n_points, max_iter=max_iter, tol=tol)
    S0, _ = state.rollout(state.warm_start)
    slack0 = np.maximum(np.asarray(nlp.barrier_args.map(M)(S0[1:].T)), 0.0)   # feasible start t = max(0, g)
    x0 = np.concatenate([state.warm_start.ravel(), S0[1:].ravel(), slack0.ravel(order='F')])
    n_x = x0.size
    lbx = np.concatenate([np.full(N_INPUT * M + N_ADM * M, -np.inf), np.zeros(N_SLACK * M)])
    ubx = np.full(n_x, np.inf)
    if input_bounds:
        lbx[:N_INPUT * M] = np.tile(cfg.u_min, M)
        ubx[:N_INPUT * M] = np.tile(cfg.u_max, M)
    n_defects = N_ADM * M
    lbg = np.zeros(n_defects + N_SLACK * M)
    ubg = np.concatenate([np.zeros(n_defects), np.full(N_SLACK * M, np.inf)])
    t0 = time.perf_counter()
    sol = nlp.solver(x0=x0, p=_parameters(state), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    stats = nlp.solver.stats()
    U = np.asarray(sol['x'][:N_INPUT * M]).reshape(M, N_INPUT)
    return ReferenceSolution(U=U, cost=state.cost(U), solve_ms=solve_ms, build_ms=nlp.build_ms if built else 0.0,
                             iterations=int(stats['iter_count']), status=str(stats['return_status']))


def ilqr_solve(state: RecordedState, *, iterations: int,
               barrier_model_width: float | None = None) -> tuple[np.ndarray, float, float]:
    """The controller's solve of the recorded step: (U (M, 2), cost, ms) after `iterations` iLQR iterations.

    `barrier_model_width` overrides the configured one (the cost is always problem (54)'s).
    """
    if barrier_model_width is not None:
        state = replace(state, config=replace(state.config, barrier_model_width=barrier_model_width))
    t0 = time.perf_counter()
    result = solve(state.problem(), initial_state(state.o), state.warm_start,
                   settings=ILQRSettings(max_iterations=iterations, tolerance=state.config.tolerance))
    return result.U, result.cost, 1e3 * (time.perf_counter() - t0)


def cost_ratio(cost: float, reference_cost: float, config: ControllerConfig) -> float:
    """cost / reference_cost, both shifted by -lambda log(alpha).

    The Lorentzian term lambda log(d^2 + alpha) makes (54a) negative near the target, where a plain
    ratio means nothing; minus its floor lambda log(alpha) it is lambda log(1 + d^2/alpha) >= 0,
    the same problem up to a constant.
    """
    w = config.weights()
    floor = w.lam * np.log(w.alpha)
    return (cost - floor) / (reference_cost - floor)


_SOLVED = ('Solve_Succeeded', 'Solved_To_Acceptable_Level')   # IPOPT statuses counted as solved


def compare(states: list[RecordedState], *, ilqr_iterations: int | None = None, max_iter: int = 200,
            tol: float = 1e-8, progress: Callable[[str], None] | None = None) -> dict:
    """iLQR against IPOPT on the same recorded problems, both costs by the same rollout.

    Args:
        states: recorded control steps (see `record_states`).
        ilqr_iterations: iLQR iterations per solve; default the configured C.
        max_iter, tol: passed to `solve_reference`.
        progress: called with a line after each state (IPOPT takes ~10-30 s per state, twice).

    Returns:
        {'name', 'step_ms' (IPOPT solve {median, p95}), 'ilqr_step_ms' ({median, p95}), 'build_ms'
        (NLP builds, total), 'cost_ratio' (mean of `cost_ratio`, iLQR over IPOPT), 'cost_ratio_max',
        'cost_ratio_median' (near o* IPOPT's shifted cost is small and single ratios reach 35),
        'cost_ratios' (per state, in the order given),
        'ipopt_iterations' (median), 'ipopt_failures' (neither solved nor at IPOPT's acceptable level),
        'states', 'gp_points', 'converged_cost_ratio' (mean ratio after CONVERGED_ITERATIONS iLQR
        iterations, with the ramp's own derivatives and with a softplus model of KINK_MODEL_WIDTH at
        the barrier's kink, where IPOPT's solutions sit), 'warm_start_cost_ratio' (mean: where the C
        iterations start), 'ipopt_inputs_beyond_bounds' (mean fraction of IPOPT's optimal inputs
        outside [u_min, u_max]: (54) leaves them unbounded), 'input_bounded' (the same against IPOPT
        with the input bounds imposed: {'cost_ratio' (mean, of the plan the controller executes and
        shifts into its next warm start: the saturated iLQR plan, or the warm start when that is
        cheaper), 'cost_ratio_max',
        'warm_start_cost_ratio', 'step_ms', 'ipopt_failures'})}.
    """
    if not states:
        raise ValueError('compare: need at least one recorded state')
    ilqr_solve(states[0], iterations=1)       # load the numba kernels outside the timing
    ilqr_ms, ref_ms, ratios, iters = [], [], [], []
    converged: dict[str, list[float]] = {'ramp': [], f'softplus_model_{KINK_MODEL_WIDTH:g}': []}
    build_ms, failures = 0.0, 0
    warm, beyond = [], []
    bounded: dict[str, list] = {'ratios': [], 'warm': [], 'ms': [], 'failures': []}
    for state in states:
        cfg = state.config
        U, cost, ms = ilqr_solve(state, iterations=ilqr_iterations or cfg.iterations)
        ref = solve_reference(state, max_iter=max_iter, tol=tol)
        ilqr_ms.append(ms)
        ref_ms.append(ref.solve_ms)
        ratios.append(cost_ratio(cost, ref.cost, cfg))
        warm_cost = state.cost(state.warm_start)
        warm.append(cost_ratio(warm_cost, ref.cost, cfg))
        beyond.append(np.mean((ref.U < np.asarray(cfg.u_min) - 1e-9) | (ref.U > np.asarray(cfg.u_max) + 1e-9)))
        ref_b = solve_reference(state, max_iter=max_iter, tol=tol, input_bounds=True)
        # the controller executes the saturated plan, or the (saturated) warm start when that is cheaper
        executed_cost = min(state.cost(np.clip(U, cfg.u_min, cfg.u_max)), warm_cost)
        bounded['ratios'].append(cost_ratio(executed_cost, ref_b.cost, cfg))
        bounded['warm'].append(cost_ratio(warm_cost, ref_b.cost, cfg))
        bounded['ms'].append(ref_b.solve_ms)
        bounded['failures'].append(ref_b.status not in _SOLVED)
        for key, width in zip(converged, (0.0, KINK_MODEL_WIDTH)):
            long_cost = ilqr_solve(state, iterations=CONVERGED_ITERATIONS, barrier_model_width=width)[1]
            converged[key].append(cost_ratio(long_cost, ref.cost, cfg))
        iters.append(ref.iterations)
        build_ms += ref.build_ms
        failures += ref.status not in _SOLVED
        if progress is not None:
            progress(f'state {len(ratios)}/{len(states)}: IPOPT {ref.solve_ms / 1e3:.1f} s, iLQR {ms:.1f} ms, '
                     f'cost ratio {ratios[-1]:.3f}')
    return {'name': 'casadi-ipopt', 'step_ms': summary_ms(1e-3 * np.asarray(ref_ms)), 'ilqr_step_ms': summary_ms(1e-3 * np.asarray(ilqr_ms)),
            'build_ms': build_ms, 'cost_ratio': float(np.mean(ratios)), 'cost_ratio_max': float(np.max(ratios)),
            'cost_ratio_median': float(np.median(ratios)), 'cost_ratios': [float(r) for r in ratios],
            'ipopt_iterations': float(np.median(iters)), 'ipopt_failures': failures, 'states': len(states),
            'gp_points': sorted({s.n_points for s in states}),
            'converged_cost_ratio': {key: float(np.mean(v)) for key, v in converged.items()},
            'warm_start_cost_ratio': float(np.mean(warm)), 'ipopt_inputs_beyond_bounds': float(np.mean(beyond)),
            'input_bounded': {'cost_ratio': float(np.mean(bounded['ratios'])),
                              'cost_ratio_max': float(np.max(bounded['ratios'])),
                              'warm_start_cost_ratio': float(np.mean(bounded['warm'])),
                              'step_ms': summary_ms(1e-3 * np.asarray(bounded['ms'])), 'ipopt_failures': int(sum(bounded['failures']))}}
