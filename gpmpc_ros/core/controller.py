"""The paper's GPMPC controller and its two baselines as configurations of one implementation.

- GPMPC: nominal model + online GP residual, uncertainty through the ADM, Lorentzian terminal cost.
- T-MPC: nominal model only (no GP, no covariance).
- Q-GPMPC: GPMPC with the quadratic terminal cost l_f = d^2.

One `Controller.step(o_k)` is one pass of Algorithm 1: learn the transition observed since the last
step, warm-start from the shifted previous solution, run C iLQR iterations, saturate, apply u_k.
Unlike Algorithm 1, the GP hyperparameters are refitted every `gp_refit_every` new points, not at
every step; adding a point is an O(N^2) update.

`act(o_k)` then `prepare()` split that pass in two for a camera loop (a real-time iteration,
Diehl et al. 2005): `prepare` learns and solves for the model's prediction of o_{k+1} while the next
frame is on its way, and `act` answers the measured o_{k+1} at once with the prepared first input
and the iLQR's feedback gain, so the solve is no longer between image and command.
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping
from concurrent.futures import CancelledError, Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .adm import COMPLETE, PAPER, covariance, initial_state
from .checks import check_field, is_integer, is_real
from .costs import EXACT, GAUSS_NEWTON, N_BOX, check_cost_inputs
from .dmpc import CostWeights, DMPCProblem
from .gp import KEEP_RULES, MAX_BUDGET, NOISE_VAR_BOUNDS, ResidualGP
from .ilqr import ILQRResult, ILQRSettings, solve
from .nominal import N_INPUT, N_STATE, lag_map, nominal_step
from .plant import MAX_PERIOD_S
from .refit_pool import refit_pool, stop_background_refits
from .visibility import filter_first_input

KINDS = ('gpmpc', 'tmpc', 'qgpmpc')
#: The paper's parameter sets: its Section 5 experiment and its Table 1 simulation.
SCENARIOS = ('experiment', 'table1')
#: Longest horizon M [steps]: the solver's arrays grow as M (30 + 2)^2, and at T = 0.05 s it looks 10 s ahead.
MAX_HORIZON = 200
PROPAGATIONS = {'paper': PAPER, 'complete': COMPLETE}
REFIT_MODES = ('inline', 'background')
CURVATURES = {'gauss-newton': GAUSS_NEWTON, 'exact': EXACT}
#: Fractions of the solver's plan tried, saturated, when the warm start it would keep is zero inputs (`_executable`).
REST_STEP_FRACTIONS = (0.5, 0.25, 0.125, 0.0625, 0.03125)


@dataclass(frozen=True)
class ControllerConfig:
    """Every parameter of the controller; units SI, angles in rad. Validated on construction."""

    kind: str = 'gpmpc'                                   # gpmpc | tmpc | qgpmpc
    T: float = 0.05                                       # [s] sample time
    y_c: float = 0.2                                      # [m] feature height above the optical axis
    horizon: int = 20                                     # M
    iterations: int = 2                                   # C, iLQR iterations per step
    cold_start_iterations: int = 0                        # iLQR iterations without a warm start; 0 = iterations
    tolerance: float = 1e-6                               # iLQR early stop on relative cost decrease
    Q: tuple[float, ...] = (1.0, 3.0, 0.5, 0.0, 0.0)      # diag of Q
    R: tuple[float, ...] = (0.01, 0.01)                   # diag of R
    o_star: tuple[float, ...] = (-0.5, 0.35, math.pi / 6, 0.0, 0.0)   # target o*
    eta: float = 1.0                                      # (28)
    lam: float = 1.0                                      # lambda of (28)
    alpha: float = 0.001                                  # (28)
    box_min: tuple[float, float] = (-0.58, 0.0)           # visibility box, x_i and y_i lower
    box_max: tuple[float, float] = (0.58, 0.38)           # upper
    b1: float = 100.0                                     # upper barrier weight (48)
    b2: float = 100.0                                     # lower barrier weight (48)
    quantile: float = 2.0                                 # std multiplier of the tightening (41)
    barrier_model_width: float = 0.0                      # solver: softplus curvature at the barrier kink
    visibility_filter: bool = True                        # first input nearest the plan's with s_1, s_2 in the box
    filter_error_window: int = 30                         # the filter's box shrinks by the largest one-step error
                                                          #     of x_i, y_i over this many transitions; 0 = none
    u_min: tuple[float, float] = (-1.0, -0.5)             # [m/s, rad/s]
    u_max: tuple[float, float] = (1.0, 0.5)               # [m/s, rad/s]
    noise_var: tuple[float, ...] = (1e-3,) * 5            # GP likelihood noise variance (Table 1's Sigma_eps)
    process_noise_var: tuple[float, ...] = (0.0,) * 5     # Sigma_eps of eq. (39): the plant's own noise
    nominal_lag_gain: tuple[float, float] = (1.0, 1.0)    # known actuator lag a per channel in m (1: eq. 11)
    propagation: str = 'paper'                            # paper (eq. 39) | complete (erratum 5)
    terminal_hessian: str = 'exact'                       # solver's terminal curvature: exact | gauss-newton
    gp_budget: int = 200                                  # max GP training points
    gp_keep: str = 'informative'                          # eviction rule: informative | recent
    gp_refit_every: int = 10                              # refit hyperparameters every N new points
    gp_refit: str = 'inline'                              # inline (reproducible) | background (off the control path)
    gp_learn_noise: bool = True                           # fit the likelihood noise, starting from noise_var
    ahead_tolerance: float = 0.05                         # act: largest |o_k - predicted o_k| answered by feedback
    solve_budget: float = 0.0                             # [s wall] no iLQR iteration after the first that would
                                                          #     end later into a warm solve; 0 = none (reproducible)
    cold_solve_budget: float = 0.0                        # [s wall] the same for a cold solve (cold_start_iterations)
    solver_threads: int = 2                               # 1: a solve runs on the calling thread; 2: its forward
                                                          #     passes share each stage's GP outputs with a second, which
                                                          #     also computes a linearising pass's derivatives a stage
                                                          #     behind. The same numbers either way
    goal_tolerance: tuple[float, float, float] = (0.01, 0.01, 0.035)   # |e_x|, |e_y|, |e_theta|

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            allowed, is_kind = _FIELD_KINDS['tuple' if f.type.startswith('tuple[') else f.type]
            check_field(is_kind(value), f.name, allowed, value)
            # held as Python's, sequences as tuples of floats: plain values in to_dict, YAML and JSON, and
            # a validated config that nothing can change (an array or a list given would stay mutable)
            if isinstance(value, np.generic):
                object.__setattr__(self, f.name, value.item())
            elif f.type.startswith('tuple['):
                object.__setattr__(self, f.name, tuple(float(v) for v in value))
        check_field(self.kind in KINDS, 'kind', f'one of {KINDS}', self.kind)
        check_field(self.propagation in PROPAGATIONS, 'propagation', f'one of {tuple(PROPAGATIONS)}',
               self.propagation)
        check_field(self.gp_keep in KEEP_RULES, 'gp_keep', f'one of {KEEP_RULES}', self.gp_keep)
        check_field(self.terminal_hessian in CURVATURES, 'terminal_hessian', f'one of {tuple(CURVATURES)}',
               self.terminal_hessian)
        check_field(self.gp_refit in REFIT_MODES, 'gp_refit', f'one of {REFIT_MODES}', self.gp_refit)
        for name in ('T', 'y_c', 'alpha'):
            value = getattr(self, name)
            check_field(math.isfinite(value) and value > 0, name, '> 0', value)
        check_field(self.T <= MAX_PERIOD_S, 'T', f"<= {MAX_PERIOD_S:g} s (the plant's longest step)", self.T)
        for name in ('eta', 'lam', 'b1', 'b2', 'quantile', 'tolerance', 'ahead_tolerance', 'barrier_model_width',
                     'solve_budget', 'cold_solve_budget'):
            value = getattr(self, name)
            check_field(math.isfinite(value) and value >= 0, name, '>= 0', value)
        for name, low in (('horizon', 1), ('iterations', 1), ('cold_start_iterations', 0), ('gp_budget', 1),
                          ('gp_refit_every', 1), ('filter_error_window', 0)):
            value = getattr(self, name)
            check_field(value >= low, name, f'an integer >= {low}', value)
        check_field(self.horizon <= MAX_HORIZON, 'horizon', f'<= {MAX_HORIZON}', self.horizon)
        check_field(self.gp_budget <= MAX_BUDGET, 'gp_budget', f'<= {MAX_BUDGET}', self.gp_budget)
        check_field(self.solver_threads in (1, 2), 'solver_threads', '1 or 2', self.solver_threads)
        for name, n in (('Q', N_STATE), ('R', N_INPUT), ('o_star', N_STATE), ('noise_var', N_STATE), ('process_noise_var', N_STATE),
                        ('box_min', 2), ('box_max', 2), ('u_min', N_INPUT), ('u_max', N_INPUT),
                        ('goal_tolerance', 3)):
            value = np.asarray(getattr(self, name), dtype=float)
            check_field(value.shape == (n,) and bool(np.all(np.isfinite(value))), name, f'{n} finite numbers',
                   getattr(self, name))
        low, high = NOISE_VAR_BOUNDS
        noise_var = np.asarray(self.noise_var)
        check_field(bool(np.all((noise_var >= low) & (noise_var <= high))), 'noise_var',
               f"within the GP's noise_var_bounds {NOISE_VAR_BOUNDS}", self.noise_var)
        lag_map(np.asarray(self.nominal_lag_gain, float))
        for name in ('Q', 'R', 'process_noise_var'):
            check_field(bool(np.all(np.asarray(getattr(self, name)) >= 0)), name,
                   'non-negative entries (a positive semi-definite diagonal)', getattr(self, name))
        check_field(bool(np.all(np.asarray(self.goal_tolerance) > 0)), 'goal_tolerance',
               'positive entries (at 0 the goal is never reached)', self.goal_tolerance)
        check_field(bool(np.all(np.asarray(self.u_min) < np.asarray(self.u_max))), 'u_min', '< u_max', self.u_min)
        check_cost_inputs(Q=np.diag(self.Q), R=np.diag(self.R), o_star=np.asarray(self.o_star, float),
                          box_lo=np.asarray(self.box_min, float), box_hi=np.asarray(self.box_max, float))
        # A target outside the box, or with the feature on or below the optical axis, is one the camera
        # cannot hold: the robot drove to the box's edge instead.
        x_star, y_star = self.o_star[:2]
        check_field(self.box_min[0] <= x_star <= self.box_max[0] and self.box_min[1] <= y_star <= self.box_max[1]
               and y_star > 0.0, 'o_star', 'inside the visibility box box_min..box_max in x_i, y_i, with y_i > 0',
               self.o_star)

    @classmethod
    def table1(cls, kind: str = 'gpmpc', **overrides) -> ControllerConfig:
        """The paper's simulation parameters (Table 1)."""
        _check_names(overrides)
        return cls(kind=kind, **overrides)

    @classmethod
    def experiment(cls, kind: str = 'gpmpc', **overrides) -> ControllerConfig:
        """The paper's TurtleBot2 experiment parameters (Section 5), at the 30 fps camera rate."""
        # From zeros, C = 2 iterations end far from a minimum: at o_0 the first plan left the box (x_i to
        # 0.75, cost 2706 against 737 converged) and its first command, reversing, pushed the tag out of
        # the image (corner at 0.532 of 0.536) in 1 of 3 real-time starts. On Table 1 the converged first
        # plan is the worse one (GPMPC then stalled at e_theta 0.23-0.34 in 4 of 9 starts): C there.
        # Section 5 does not give C. With Table 1's C = 2 the plans never converged (from 30-70 % of the way
        # to the cost a converged solve finds) and the turn rate alternated between its bounds (133
        # reversals of >= 0.2 rad/s in 20 s); in the lock-step loop 1 of 6 starts was still 0.02-0.04 off at
        # 40 s. C = 10 (~8 used on average, ~14 ms a solve) reached the tolerance at 11.5-12.0 s in 12 of 12
        # sim seeds, smoothly; C = 5 in 11 of 12 (11.6-34.2 s).
        params = dict(T=1.0 / 30.0, Q=(0.1, 0.4, 0.05, 0.0, 0.0), R=(0.003, 0.003), iterations=10,
                      cold_start_iterations=50,
                      o_star=(-0.15, 0.2, 0.0, 0.0, 0.0), box_min=(-0.38, 0.0), box_max=(0.58, 0.26),
                      u_min=(-0.2, -0.2), u_max=(0.2, 0.2))
        _check_names(overrides)
        params.update(overrides)
        return cls(kind=kind, **params)

    @classmethod
    def from_dict(cls, values: Mapping) -> ControllerConfig:
        """Build from plain values (YAML/ROS parameters); unknown keys are an error naming them."""
        if not isinstance(values, Mapping):
            raise ValueError(f'controller parameters: must be a mapping of names to values, got {values!r}')
        _check_names(values)
        return cls(**{k: tuple(v) if isinstance(v, (list, np.ndarray)) else v for k, v in values.items()})

    def to_dict(self) -> dict:
        """Plain values, the inverse of `from_dict`."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def weights(self) -> CostWeights:
        """The cost weights the DMPC kernels take; Q-GPMPC's quadratic terminal cost is lambda = 0."""
        lam = 0.0 if self.kind == 'qgpmpc' else self.lam
        eta = 1.0 if self.kind == 'qgpmpc' else self.eta
        return CostWeights(Q=np.diag(self.Q).astype(float), R=np.diag(self.R).astype(float),
                           o_star=np.asarray(self.o_star, float), eta=eta, lam=lam, alpha=self.alpha,
                           box_lo=np.asarray(self.box_min, float), box_hi=np.asarray(self.box_max, float),
                           b_hi=self.b1, b_lo=self.b2, quantile=self.quantile,
                           barrier_model_width=self.barrier_model_width,
                           curvature=CURVATURES[self.terminal_hessian])

    def goal_reached(self, o: np.ndarray) -> bool:
        """Whether o is inside the experiment's tolerance around o* (x_i, y_i, theta)."""
        err = np.abs(np.asarray(o[:3]) - np.asarray(self.o_star[:3]))
        return bool(np.all(err < np.asarray(self.goal_tolerance)))


def _checked_state(o: np.ndarray) -> np.ndarray:
    try:
        state = np.asarray(o, dtype=float)
    except (TypeError, ValueError):   # numpy's own words ('could not convert string to float') named no input
        state = None
    if state is None or state.shape != (N_STATE,) or not np.all(np.isfinite(state)):
        got = repr(o) if state is None else state
        raise ValueError(f'o: expected {N_STATE} finite values [x, y, theta, v, w], got {got}')
    return state


def _check_deadline(deadline: float | None) -> None:
    """Refuse a deadline the solver cannot compare with its clock (NaN passed for none, a string failed deep in it)."""
    if deadline is not None and not (is_real(deadline) and math.isfinite(deadline)):
        raise ValueError(f'deadline: must be None or a finite time.perf_counter() value [s], got {deadline!r}')


#: ControllerConfig fields the controller node declares as parameters (with their descriptions) and
#: `gpmpc replay` reads from its YAML: cost, target, limits and GP budget. Declared with the scenario's
#: values as defaults, checked by ControllerConfig (a bad value stops the node at start, named).
TUNABLE = {
    'Q': 'diagonal of the stage weight Q of (43) on [x_i, y_i, theta, v, w]',
    'R': 'diagonal of the input weight R of (43) on [v, w]',
    'o_star': 'target o* = [x_i, y_i, theta [rad], v [m/s], w [rad/s]]',
    'box_min': 'visibility box (47), lower [x_i, y_i]',
    'box_max': 'visibility box (47), upper [x_i, y_i]',
    'b1': 'weight of the upper visibility barrier (48)',
    'b2': 'weight of the lower visibility barrier (48)',
    'quantile': 'standard deviations by which the barriers tighten the box (41): mu +- quantile sqrt(Sigma_ii) '
                '(the paper prints 2 Sigma_ii; docs/DESIGN.md erratum 6)',
    'visibility_filter': 'apply the input nearest the plan\'s first one whose predicted next image point, '
                         'tightened by quantile std, is inside the box, and from which some next input '
                         'keeps the one after inside too (a safety filter with one step of look-ahead)',
    'filter_error_window': 'the visibility filter\'s box shrinks by the largest one-step prediction error of '
                           'x_i, y_i over this many transitions (0 = no margin)',
    'u_min': 'lower input bounds [v [m/s], w [rad/s]]; commands are saturated to them',
    'u_max': 'upper input bounds [v [m/s], w [rad/s]]',
    'eta': 'terminal cost (44): weight eta of d^2 = ||mu - o*||_Q (Q-GPMPC uses 1)',
    'lam': 'terminal cost (44): weight lambda of the Lorentzian log(d^2 + alpha) (Q-GPMPC uses 0)',
    'alpha': 'terminal cost (44): alpha of the Lorentzian, the squared distance where it flattens',
    'propagation': 'covariance propagation of the ADM: paper (eq. 39) | complete (Jacobian form, erratum 5)',
    'gp_budget': 'GP training points kept (beyond it, gp_keep says which point goes)',
    'gp_keep': 'GP eviction rule: informative (drop the point the posterior needs least) | recent (oldest)',
    'goal_tolerance': 'target reached (zero Twist) while |e_x|, |e_y|, |e_theta [rad]| are all below these',
}


def scenario_config(scenario: str, kind: str = 'gpmpc', **values) -> ControllerConfig:
    """The `scenario` preset (experiment | table1) of `kind` with parameter values on top, as the
    controller node and `gpmpc replay` take them; an `iterations` or `cold_start_iterations` of 0 keeps
    the preset's.

    Raises:
        ValueError: naming `scenario` when it is none of SCENARIOS, or the first bad value.
    """
    check_field(scenario in SCENARIOS, 'scenario', f'one of {SCENARIOS}', scenario)
    make = ControllerConfig.experiment if scenario == 'experiment' else ControllerConfig.table1
    for name in ('iterations', 'cold_start_iterations'):
        if values.get(name) == 0:
            del values[name]
    # ROS array parameters arrive as lists or array.array, YAML ones as lists: the config holds tuples.
    return make(kind, **{k: v if isinstance(v, (str, bool, int, float)) else tuple(v) for k, v in values.items()})


#: controller_node parameters that go into its ControllerConfig, besides scenario and kind.
NODE_PARAMETERS = ('y_c', 'horizon', 'iterations', 'cold_start_iterations', 'terminal_hessian', 'gp_refit_every',
                   'ahead_tolerance', 'solve_budget', 'cold_solve_budget', 'solver_threads', *TUNABLE)


def node_config(parameters: dict, **values) -> ControllerConfig:
    """The ControllerConfig controller_node builds from `parameters` (its YAML section; absent ones
    take the preset's values, as the node's defaults do), with `values` on top."""
    return scenario_config(parameters.get('scenario', 'experiment'), parameters.get('kind', 'gpmpc'),
                           **{**{k: parameters[k] for k in NODE_PARAMETERS if k in parameters}, **values})


def _check_gp(gp: ResidualGP, config: ControllerConfig, *, source) -> None:
    """A ValueError naming `source` (the GP's file, or 'gp') if `gp` cannot serve a controller of `config`:
    other inputs or outputs than z = [o; u] and o, another budget than gp_budget, or transitions learnt
    at another T."""
    if gp.log_params.shape != (N_STATE, N_STATE + N_INPUT + 2):
        p, columns = gp.log_params.shape
        raise ValueError(f'{source}: {columns - 2} inputs and {p} outputs, the controller needs '
                         f'{N_STATE + N_INPUT} inputs z = [o; u] and {N_STATE} outputs')
    if gp.budget != config.gp_budget:  # before, the GP's budget won without a word
        raise ValueError(f'{source}: its GP keeps up to {gp.budget} points, gp_budget is {config.gp_budget}: set '
                         f'gp_budget to {gp.budget}, or name another gp_file to learn anew')
    # Its residuals are one step's: learnt at 30 Hz (experiment), they are wrong at 20 Hz (table1).
    if gp.sample_period is not None and not math.isclose(gp.sample_period, config.T, rel_tol=1e-9):
        raise ValueError(f'{source}: its GP learnt transitions of T = {gp.sample_period:g} s, the controller '
                         f'steps at T = {config.T:g} s (another scenario?): name another gp_file to learn anew')


def _check_names(values: Mapping) -> None:
    """A ValueError naming the keys of `values` that are no ControllerConfig field."""
    names = {f.name for f in fields(ControllerConfig)}
    unknown = sorted(set(values) - names, key=str)
    if unknown:
        raise ValueError(f'unknown controller parameter(s) {unknown}; known: {sorted(names)}')


#: A ControllerConfig field's declared type -> (what its value must be, whether a value is one); numpy
#: scalars of the right kind count.
_FIELD_KINDS = {
    'float': ('a real number (not a bool or a string)', is_real),
    'int': ('an integer (not a bool)', is_integer),
    'bool': ('true or false', lambda v: isinstance(v, (bool, np.bool_))),
    'str': ('a string', lambda v: isinstance(v, str)),
    'tuple': ('a sequence of real numbers (not bools or strings)',
              lambda v: (isinstance(v, (tuple, list)) or isinstance(v, np.ndarray) and v.ndim == 1)
              and all(map(is_real, v))),
}


@dataclass
class Prediction:
    """The last solve's predicted horizon: mean and std of o over M+1 steps, and the inputs."""

    mean: np.ndarray
    std: np.ndarray
    inputs: np.ndarray


@dataclass(frozen=True)
class Prepared:
    """A solution made in advance for the predicted next state (`Controller.prepare`)."""

    o: np.ndarray       # (5,) the predicted o_{k+1} it was solved for
    u: np.ndarray       # (2,) its first input, before saturation
    gain: np.ndarray    # (2, 5) du/do of the iLQR's last backward pass (K_0 on the mean); 0 if it kept its warm start
    U: np.ndarray       # (M, 2) the saturated solution, warm start of a full solve at o_{k+1}


@dataclass
class Controller:
    """Stateful GPMPC / T-MPC / Q-GPMPC controller.

    `stats` describes the last step: gp_update_ms, solve_ms, step_ms, step_cpu_ms [ms], gp_size, gp_refit
    ('', 'inline' or what `manage_refits` did), skipped_transitions (a count over the run), iterations, cost
    (54a) of the executed plan, reg (the solver's last Levenberg-Marquardt mu), step_sizes (the line
    search's accepted alpha per iteration, 0 rejected), cold (solved without a warm start), kept_warm_start,
    visibility and visibility_margin (the filter's action and margin), ahead and prepare_ms (`act`,
    `prepare`).
    """

    config: ControllerConfig
    gp: ResidualGP | None = None
    prediction: Prediction | None = None
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        cfg = self.config
        if self.gp is not None and cfg.kind == 'tmpc':
            raise ValueError("kind: 'tmpc' (T-MPC) is the nominal model only and takes no GP; "
                             "'gpmpc' or 'qgpmpc' use one")
        if self.gp is not None:
            _check_gp(self.gp, cfg, source='gp')
        if self.gp is None and cfg.kind != 'tmpc':
            self.gp = ResidualGP(budget=cfg.gp_budget, noise_var=np.asarray(cfg.noise_var, float),
                                 refit_every=cfg.gp_refit_every, keep=cfg.gp_keep,
                                 learn_noise=cfg.gp_learn_noise, sample_period=cfg.T)
        self._refit: Future | None = None
        self._settings = ILQRSettings(max_iterations=cfg.iterations, tolerance=cfg.tolerance)
        self._cold_settings = ILQRSettings(max_iterations=cfg.cold_start_iterations or cfg.iterations,
                                           tolerance=cfg.tolerance)
        self._weights = cfg.weights()
        self._lag = lag_map(np.asarray(cfg.nominal_lag_gain, float))
        self._u_min = np.asarray(cfg.u_min, float)
        self._u_max = np.asarray(cfg.u_max, float)
        # T-MPC never evaluates a GP, but the numba kernels are typed on a GP's arrays.
        self._no_gp = ResidualGP(budget=1).kernel_arrays()
        # |x_i, y_i - model mean| of the latest transitions: the visibility filter's margin
        self._model_errors: deque[np.ndarray] = deque(maxlen=cfg.filter_error_window)
        # |h| of one sample beyond these is a bad measurement or a reset (a moved robot), not a model error:
        # the feature across the whole visibility box, the heading a quarter turn off, a velocity twice the
        # input range from its command. The largest (Table 1 seed 0, experiment seeds 0 and 1): Table 1 0.03
        # (of 1.16), 0.02 (0.38), 0.024 rad, 0.89 m/s (4), 0.49 rad/s (2); experiment 0.01 (0.96), 0.002
        # (0.26), 0.007 rad, 0.19 (0.8), 0.2 (0.8).
        # Learnt, one such point poisoned the GP for good: a feature at 1e300, every later command zero.
        self._residual_limit = np.concatenate([np.subtract(cfg.box_max, cfg.box_min), [math.pi / 2],
                                               2.0 * (self._u_max - self._u_min)])
        self.stats.setdefault('skipped_transitions', 0)
        self.reset(keep_gp=True)

    def __getstate__(self) -> dict:
        """What pickle and deepcopy copy: everything but a background refit in flight (a handle on the
        worker process, which pickles not), which stays this controller's; the copy starts its own when due."""
        state = self.__dict__.copy()
        state['_refit'] = None
        return state

    def reset(self, *, keep_gp: bool = False, cold: bool = True) -> None:
        """Forget the warm start and the last transition; also the GP unless `keep_gp`. The next solve
        runs `cold_start_iterations` if `cold`, else C (e.g. when another controller is driving)."""
        if self.gp is not None and not keep_gp:
            self.gp.reset()
            self._refit = None          # a fit of the forgotten data must not be adopted
        self._model_errors.clear()      # the margin of a new run is its own
        self._U = np.zeros((self.config.horizon, N_INPUT))
        self._cold = cold
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._reg: float | None = None
        self._first_alpha = 0
        self._acted: tuple[np.ndarray, np.ndarray] | None = None   # (o_k, u_k) of `act`, not learnt yet
        self.prepared: Prepared | None = None
        self.prediction = None

    def learn(self, o_prev: np.ndarray, u_prev: np.ndarray, o: np.ndarray, *, background: bool = True) -> None:
        """Add the residual of one observed transition, h = o - m(o_prev, u_prev) (eq. 15), after
        keeping the model's error on it for the visibility filter's margin (T-MPC: the nominal model's).
        A residual no model error of one sample explains (`implausible_residuals`) is neither: it is
        counted in `stats['skipped_transitions']`.

        background: start or adopt a background refit here (see `step`).
        """
        cfg = self.config
        z = np.concatenate([o_prev, u_prev])
        zl = self._lag @ z
        residual = o - nominal_step(zl[:N_STATE], zl[N_STATE:], cfg.T, cfg.y_c)
        if self.implausible_residuals(residual):
            self.stats['skipped_transitions'] += 1
            return
        if cfg.visibility_filter and cfg.filter_error_window:
            learnt = np.zeros(N_STATE) if self.gp is None else self.gp.predict(z)[0]
            self._model_errors.append(np.abs(residual - learnt)[:N_BOX])   # before the GP learns this point
        if self.gp is None:
            return
        self.gp.add(z, residual)
        if self.config.gp_refit == 'inline':
            self.stats['gp_refit'] = 'inline' if self.gp.maybe_refit() else ''
        else:
            self.stats['gp_refit'] = self.manage_refits() if background else ''

    def implausible_residuals(self, residuals: np.ndarray) -> np.ndarray:
        """Per residual h (..., 5): whether it is non-finite or beyond what one sample's model error can be
        (a bad measurement or a reset, see `__post_init__`)."""
        return ~np.all(np.abs(residuals) <= self._residual_limit, axis=-1)

    def manage_refits(self) -> str:
        """Background refits: adopt one that has finished, else start one on a snapshot when due.

        Returns what it did: '' (nothing), 'started', 'adopted' or 'failed'.
        """
        if self.gp is None or self.config.gp_refit == 'inline':
            return ''
        if self._refit is not None:
            return self.adopt_refit() or ''
        if not self.gp.refit_due:
            return ''
        self._refit = refit_pool().submit(self.gp.refit_job())
        return 'started'

    def adopt_refit(self) -> str | None:
        """Adopt a finished background refit now (~6 ms: the factors are rebuilt), e.g. right after a
        command went out rather than at the start of the next step; None if none has finished.

        Returns 'adopted', or 'failed' when the worker process died (a new one serves the next refit).
        """
        if self._refit is None or not self._refit.done():
            return None
        future, self._refit = self._refit, None
        try:
            log_params = future.result()
        except (BrokenProcessPool, CancelledError):   # the worker died or was stopped
            stop_background_refits()
            return 'failed'
        self.gp.set_log_params(log_params)
        return 'adopted'

    def step(self, o: np.ndarray, *, background: bool = True, deadline: float | None = None) -> np.ndarray:
        """One control step from the measured o_k; returns the saturated u_k [v_d, w_d].

        deadline: a `time.perf_counter()` value by which the iLQR iterations after the first end (as
        `ilqr.solve` takes it; with `solve_budget`, the earlier of the two counts; a cold solve is exempt
        from both, and only `cold_solve_budget` cuts it), e.g. a latency budget counted from the image's
        stamp; None = only `solve_budget`.

        background: start or adopt background refits in the step (an adoption rebuilds the factors,
        ~6-12 ms at 200 points). False: the caller does, with `manage_refits`, once the command is out.
        Measured in a 30 fps experiment loop (900 steps): step p99 27.3 -> 12.3 ms, GP-update p99
        18.3 -> 2.9 ms; adoptions had been the slowest 6 % of steps.

        Raises:
            ValueError: naming o, for a state that is not 5 finite numbers; naming deadline, for one that
                is neither None nor a finite number; or starting 'solve:', when the
                solve found no finite plan or failed numerically (a horizon that diverged): the controller is
                then reset as by `reset(keep_gp=True)`, and the next step solves afresh.
        """
        o = _checked_state(o)
        _check_deadline(deadline)
        self._learn_acted(background=background)
        self.prepared = None
        t0, cpu0 = time.perf_counter(), time.thread_time()
        if self._last is not None:
            self.learn(*self._last, o, background=background)
        t1 = time.perf_counter()
        u = self.solve(o, deadline=deadline)
        self._last = (o, u)
        t2 = time.perf_counter()
        # CPU time beside wall time: a step far longer in wall time waited for a core (other processes).
        self.stats.update(gp_update_ms=1e3 * (t1 - t0), solve_ms=1e3 * (t2 - t1), step_ms=1e3 * (t2 - t0),
                          step_cpu_ms=1e3 * (time.thread_time() - cpu0),
                          gp_size=0 if self.gp is None else self.gp.n_points)
        return u

    def act(self, o: np.ndarray, *, background: bool = True, deadline: float | None = None) -> np.ndarray:
        """u_k for the measured o_k from the solution `prepare` made for its prediction ô_k:

            u_k = sat(u_0 + K_0 (o_k - ô_k))     (the iLQR's policy (63) at the first step)

        when every |o_k - ô_k| <= `ahead_tolerance`; otherwise (nothing prepared, a surprise) a full
        `step`, warm-started as it would have been. `stats['ahead']` says which. background, deadline:
        as for `step`.
        """
        o = _checked_state(o)
        _check_deadline(deadline)
        self._learn_acted(background=background)
        prepared, self.prepared = self.prepared, None
        if prepared is None or np.max(np.abs(o - prepared.o)) > self.config.ahead_tolerance:
            if prepared is not None:
                self._U = prepared.U.copy()
            u = self.step(o, background=background, deadline=deadline)
            self.stats['ahead'] = False
            return u
        t0 = time.perf_counter()
        u = np.clip(prepared.u + prepared.gain @ (o - prepared.o), self._u_min, self._u_max)
        u = self._visible_input(self.problem(), o, u, u_next=prepared.U[1] if len(prepared.U) > 1 else None)
        self._acted = (o, u)
        self.stats.update(ahead=True, gp_update_ms=0.0, solve_ms=0.0, step_ms=1e3 * (time.perf_counter() - t0))
        return u

    def prepare(self) -> None:
        """After the command of `act` (or `step`) is out: learn the transition that ended at o_k,
        then solve for ô_{k+1} = E[F(o_k, u_k)], the model's mean of the next state (33).

        The warm start is the previous solution shifted, as for `step`; `stats['prepare_ms']`.
        """
        t0 = time.perf_counter()
        self._learn_acted()
        if self._last is None:
            return
        o, u = self._last
        problem = self.problem()
        o_next = problem.predict(initial_state(o), u)[:N_STATE]
        if not np.all(np.isfinite(o_next)):
            return
        result = self._solve(problem, o_next)
        K = np.zeros((N_INPUT, N_STATE)) if result.K is None else result.K[0, :, :N_STATE]
        self.prepared = Prepared(o=o_next, u=result.U[0].copy(), gain=K.copy(), U=self.prediction.inputs.copy())
        self.stats['prepare_ms'] = 1e3 * (time.perf_counter() - t0)

    def _learn_acted(self, *, background: bool = True) -> None:
        """Learn the transition into the o_k that `act` answered by feedback (learning waits until
        the command is out), and make (o_k, u_k) the last transition."""
        if self._acted is None:
            return
        o, u = self._acted
        self._acted = None
        if self._last is not None:
            self.learn(*self._last, o, background=background)
        self._last = (o, u)

    @property
    def warm_start(self) -> np.ndarray:
        """(M, 2) input sequence the next solve starts from: the previous solution, shifted."""
        return self._U.copy()

    def problem(self) -> DMPCProblem:
        """Problem (54) with the current GP, as the next `solve` will pose it."""
        cfg = self.config
        use_gp = self.gp is not None
        return DMPCProblem(T=cfg.T, y_c=cfg.y_c, noise_var=np.asarray(cfg.process_noise_var, float),
                           weights=self._weights, gp_arrays=self.gp.kernel_arrays() if use_gp else self._no_gp,
                           use_gp=use_gp, form=PROPAGATIONS[cfg.propagation], lag=self._lag,
                           threads=cfg.solver_threads)

    def solve(self, o: np.ndarray, *, deadline: float | None = None) -> np.ndarray:
        """Solve problem (54) from o without learning; updates the warm start and the prediction.
        deadline: as for `step`."""
        _check_deadline(deadline)
        self._solve(self.problem(), o, deadline=deadline)
        return self.prediction.inputs[0].copy()

    def _solve(self, problem: DMPCProblem, o: np.ndarray, *, deadline: float | None = None) -> ILQRResult:
        cold, self._cold = self._cold, False
        settings = self._cold_settings if cold else self._settings
        if cold:   # exempt from the step's: the base is at rest or stopping; but not from its own budget
            budget, deadline = self.config.cold_solve_budget, None
        else:
            budget = self.config.solve_budget
        if budget:
            deadline = min(time.perf_counter() + budget, math.inf if deadline is None else deadline)
        try:
            try:
                result = solve(problem, initial_state(o), self._U, settings=settings, reg=self._reg,
                               first_alpha=self._first_alpha, deadline=deadline)
                self._reg, self._first_alpha = result.reg, result.first_alpha
                result, kept = self._executable(problem, o, result)
                result = self._visible(problem, o, result)
            except (ValueError, ArithmeticError) as exc:   # numpy's LinAlgError is a ValueError
                # e.g. a horizon that diverged (a huge heading, the feature passed): numba's or numpy's
                # own words alone named neither the controller nor the state
                raise ValueError(f'solve: numerical failure from o = {o.tolist()}: {exc}') from exc
            if not (math.isfinite(result.cost) and np.all(np.isfinite(result.U))):
                # e.g. a GP holding absurd data: zero inputs, cost NaN, passed off as a plan
                raise ValueError(f'solve: no finite plan from o = {o.tolist()} (cost {result.cost})')
        except ValueError:
            # Nothing of a failed solve carries over (its warm start or regularisation may be non-finite,
            # and the transition into this state did not end in a command): the next one starts afresh.
            self.reset(keep_gp=True)
            raise
        U = result.U
        self._U = np.vstack([U[1:], U[-1:]])           # warm start of the next step: shifted
        self.prediction = Prediction(mean=result.S[:, :N_STATE].copy(),
                                     std=np.sqrt(np.diagonal(covariance(result.S), axis1=-2, axis2=-1)),
                                     inputs=U)
        self.stats.update(iterations=result.iterations, cost=result.cost, reg=result.reg,
                          step_sizes=list(result.accepted), cold=cold, kept_warm_start=kept)
        return result

    def _executable(self, problem: DMPCProblem, o: np.ndarray, result: ILQRResult) -> tuple[ILQRResult, bool]:
        """The solve's plan saturated (the paper's Section 4), with the trajectory and cost (54a) of the
        saturated inputs; or the warm start, when saturating made the plan dearer than it.

        The iterations ignore the bounds, so their plan's cost says nothing about the saturated one's.
        The warm start is already saturated and its cost is known: keeping the cheaper of the two
        makes each step's executed plan no worse than the one it started from. Measured on Table 1
        (18 starts): samples outside the box in 1 start (by 0.0003) against 5 (by up to 0.0045), and
        the warm start kept in ~3 % of solves. Also, the prediction is now that of the inputs applied.
        """
        U = np.clip(result.U, self._u_min, self._u_max)
        if np.array_equal(U, result.U):
            return result, False
        s0 = initial_state(o)
        S, cost = problem.trajectory(s0, U)
        if cost <= result.start_cost:
            return replace(result, U=U, S=S, cost=cost), False
        if not np.any(self._U):
            # Zero inputs kept from rest leave the state as it is, so every later solve would repeat this
            # one and keep them too: T-MPC held zero for all 400 steps from Table 1 starts at rest at
            # x_i = 0.55. A shorter step towards the plan, saturated, that is cheaper than standing still.
            for fraction in REST_STEP_FRACTIONS:
                U = np.clip(fraction * result.U, self._u_min, self._u_max)
                S, cost = problem.trajectory(s0, U)
                if cost < result.start_cost:
                    return replace(result, U=U, S=S, cost=cost, K=None), False
        return replace(result, U=self._U.copy(), S=result.start_S, cost=result.start_cost, K=None), True

    def _visible(self, problem: DMPCProblem, o: np.ndarray, result: ILQRResult) -> ILQRResult:
        """The plan with its first input through the visibility filter, and the trajectory (54a) of that.

        When the filter moves the first input, the later inputs follow the iLQR's own policy (63)
        about the planned trajectory, u_t + K_t (s_t - s_t^plan), saturated: the next solve then
        starts from a plan consistent with the state the filter steers to. Measured on Table 1 (36
        starts): 0 outside the box against 1 with the later inputs left as planned, and the bench's
        step median ~5 % lower.
        """
        ahead = dict(u_next=result.U[1], s2=result.S[2]) if len(result.U) > 1 else {}
        u = self._visible_input(problem, o, result.U[0], s1=result.S[1], **ahead)
        if np.array_equal(u, result.U[0]):
            return result
        s0 = initial_state(o)
        U = result.U.copy()
        U[0] = u
        if result.K is not None:
            M = U.shape[0]
            S, U_policy, cost, _ = problem.rollout(s0, U, result.S, np.zeros((M, N_INPUT)), result.K, 0.0)
            saturated = np.clip(U_policy, self._u_min, self._u_max)
            if np.isfinite(cost) and np.array_equal(saturated, U_policy):
                return replace(result, U=U_policy, S=S, cost=cost, K=None)
            if np.all(np.isfinite(saturated)):
                U = saturated
        S, cost = problem.trajectory(s0, U)
        return replace(result, U=U, S=S, cost=cost, K=None)

    def _visible_input(self, problem: DMPCProblem, o: np.ndarray, u: np.ndarray, *,
                       s1: np.ndarray | None = None, u_next: np.ndarray | None = None,
                       s2: np.ndarray | None = None) -> np.ndarray:
        """u, or the input nearest to it whose predicted next state is in the box, and from which the
        plan's next input or another keeps the state after in it too (`core.visibility`); the box
        shrunk by the model's largest recent error: the tightening (41) trusts the GP's std, which at
        the edge of its data is too small (on Table 1 the misses were 1e-4 to 3e-3, up to 7 std).
        `stats['visibility']` says what it did: off, inside, moved, one-step, mean-inside or outside."""
        cfg = self.config
        if not cfg.visibility_filter:
            self.stats['visibility'] = 'off'
            return u
        margin = np.max(self._model_errors, axis=0) if self._model_errors else np.zeros(N_BOX)
        self.stats['visibility_margin'] = margin.tolist()
        box_lo, box_hi = self._weights.box_lo + margin, self._weights.box_hi - margin
        if not np.all(box_lo < box_hi):     # recent errors wider than the box: nothing to keep inside
            self.stats['visibility'] = 'outside'
            return u
        u, self.stats['visibility'] = filter_first_input(
            problem, initial_state(o), u, box_lo=box_lo, box_hi=box_hi, quantile=cfg.quantile,
            u_min=self._u_min, u_max=self._u_max, s1=s1, u_next=u_next, s2=s2)
        return u

    def save(self, path: str | Path) -> None:
        """Save the learned GP (npz); T-MPC has nothing to save."""
        if self.gp is None:
            raise ValueError('save: the T-MPC controller has no GP to save')
        self.gp.save(path)

    @classmethod
    def load(cls, path: str | Path, config: ControllerConfig) -> Controller:
        """A controller whose GP is the one saved at `path`; a ValueError naming it if the GP holds
        residuals `learn` would have skipped (a model poisoned by a bad measurement), keeps another
        number of points than `config.gp_budget`, or learnt transitions of another T; T-MPC has none
        to load. The GP learns on under `config`'s gp_keep, gp_refit_every and gp_learn_noise (before,
        the file's held, and the config's went unused without a word)."""
        if config.kind == 'tmpc':
            raise ValueError(f"{path}: kind 'tmpc': the T-MPC controller has no GP to load")
        gp = ResidualGP.load(path)
        _check_gp(gp, config, source=path)
        gp.set_learning_rules(refit_every=config.gp_refit_every, keep=config.gp_keep,
                              learn_noise=config.gp_learn_noise)
        controller = cls(config=config, gp=gp)
        residuals = controller.gp.training_data[1]
        bad = int(np.count_nonzero(controller.implausible_residuals(residuals)))
        if bad:
            limit = np.round(controller._residual_limit, 3).tolist()
            raise ValueError(f'{path}: {bad} of its {len(residuals)} residuals are beyond one sample\'s '
                             f'(|h| <= {limit}): a bad measurement was learnt; not loaded')
        return controller

