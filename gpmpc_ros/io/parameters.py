"""The parameters of perception_node, gyro_node and controller_node (ROS-free): one table that the nodes
declare their parameters from and that `gpmpc replay --params` checks a parameters file against, so
that a replay takes exactly the values the nodes take (before, it read the YAML with literal defaults
and no ranges: `timeout: .nan` switched its stale-input stop off, `horizn: 5` was ignored).

A value is checked as rclpy checks it at declaration: of the default's type (a YAML `1` is no float
for rcl), within the range with rclpy's tolerance at its ends, or one of the choices.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from gpmpc_ros.robot.heading import MAX_STILL_RATE

#: rclpy accepts a float this close to a range end (relative), as `Node.PARAM_REL_TOL`.
RANGE_REL_TOL = 1e-6
Value = bool | int | float | str | list


def choices_text(choices: Sequence[str]) -> str:
    """What a parameter of `choices` takes, for descriptors and error messages."""
    return f'one of {list(choices)}'


def expected(default: Value, *, low: float | None = None, high: float | None = None, constraint: str = '') -> str:
    """What a parameter of `default`'s type and range [low, high] (None: open) takes, for an error message;
    `constraint`: a string parameter's (`choices_text`)."""
    if isinstance(default, bool):
        return 'true or false'
    if isinstance(default, (int, float)):
        kind, fmt = ('an integer', '') if isinstance(default, int) else ('a float', 'g')
        if low is not None and high is not None:
            return f'{kind} in [{low:{fmt}}, {high:{fmt}}]'
        if low is not None:
            return f'{kind} >= {low:{fmt}}'
        return kind
    if isinstance(default, str):
        return constraint or 'a string'
    return f'a list of {type(default[0]).__name__}s such as the default {list(default)}'


def _of_type(value: Any, default: Value) -> bool:
    """Whether rcl reads `value` as a parameter of `default`'s type (no int for a float, no bool for an int)."""
    if isinstance(default, list):
        return (isinstance(value, list) and len(value) > 0
                and all(_of_type(v, default[0]) for v in value))
    return type(value) is type(default)


def _within(value: float, low: float | None, high: float | None, *, tolerance: float) -> bool:
    """Whether `value` is in [low, high] as rclpy's range check has it (NaN is not)."""
    def near(bound: float | None) -> bool:
        return bound is not None and math.isclose(value, bound, rel_tol=tolerance)

    if near(low) or near(high):
        return True
    return (low is None or value > low) and (high is None or value < high)


@dataclass(frozen=True)
class Spec:
    """One parameter as a node declares it.

    Attributes:
        name: The parameter's name.
        default: Its default, which gives its type (a list: of its first item's type).
        description: What it sets, with its units.
        low, high: Its range, ends included (numbers only; None: open).
        choices: The strings it may be (strings only; empty: any).
        read_only: Whether it is fixed once the node has started.
    """

    name: str
    default: Value
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True

    def expected(self) -> str:
        """What the parameter takes, for an error message: 'a float in [0.01, 5]'."""
        return expected(self.default, low=self.low, high=self.high,
                        constraint=choices_text(self.choices) if self.choices else '')

    def check(self, value: Any) -> Value:
        """`value`, if the node takes it.

        Raises:
            ValueError: naming the parameter, the value and what it takes.
        """
        if _of_type(value, self.default):
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            tolerance = 0.0 if isinstance(value, int) else RANGE_REL_TOL
            if ((not numeric or _within(value, self.low, self.high, tolerance=tolerance))
                    and (not self.choices or value in self.choices)):
                return value
        raise ValueError(f'parameter {self.name}={value!r} not allowed, expected {self.expected()}')


def table(*specs: Spec) -> dict[str, Spec]:
    """Name -> spec, in declaration order."""
    return {spec.name: spec for spec in specs}


#: What rclpy declares on every node: a parameters file may set them too.
RCLPY = table(
    Spec('use_sim_time', False, 'run on /clock instead of the system clock', read_only=False),
    Spec('start_type_description_service', True, 'offer the type description service'))

PERCEPTION = table(
    Spec('family', 'tag36h11', 'AprilTag family (pupil-apriltags)'),
    Spec('quad_decimate', 2.0, 'detector input decimation, 1 = full resolution (slower, finds smaller tags)',
         1.0, 8.0),
    Spec('nthreads', 1, 'detector threads', 1, 16),
    # its upper end is the family's last id: `tag_id_spec`
    Spec('tag_id', 0, 'tag id to follow, of the family\'s; -1 follows the largest tag', -1),
    Spec('roi_margin', 0.5, 'search a window this many tag sizes around the last detection first, the whole frame '
         'when the tag is not there (~1 ms instead of ~6 ms at 640x480); 0 = always the whole frame', 0.0, 10.0))


def tag_id_spec(family: str, id_count: int) -> Spec:
    """perception_node's `tag_id` for a detector of `family`, whose ids are 0 to `id_count` - 1."""
    last = id_count - 1
    return replace(PERCEPTION['tag_id'], high=last,
                   description=f'tag id to follow, of {family}\'s 0 to {last}; -1 follows the largest tag')


GYRO = table(
    Spec('initial_heading', 0.0, 'heading θ at the first IMU sample [rad]; -π/6 for the paper experiment',
         -2.0 * math.pi, 2.0 * math.pi),
    Spec('bias_duration', 1.0, 'initial still period over which the gyro bias is averaged [s]; no heading is '
         'published before it ends', 0.0, 60.0),
    Spec('max_still_rate', MAX_STILL_RATE, 'largest |mean| and spread (std) of the still period\'s yaw rates '
         '[rad/s]; a period beyond it (the robot moved) is refused with a warning and starts again (a Kobuki '
         'gyro\'s bias is ~0.01 rad/s)', 0.001, 1.0),
    Spec('report_calibration', False, 'publish z = NaN for each IMU sample of the still period instead of '
         'nothing, so that a lock-step controller (wait_for_stamps) waits for every frame\'s heading'))

#: controller_node's command of a step that missed the deadline.
FALLBACKS = ('tmpc', 'zero')


def controller_table(scenario: str = 'experiment', kind: str = 'gpmpc') -> dict[str, Spec]:
    """controller_node's parameters; those of `core.controller.TUNABLE` default to the `scenario` preset of
    `kind` (their types and ranges are every preset's).

    Raises:
        ValueError: from `scenario_config`, for a scenario or kind that is none.
    """
    # here, not at the top: perception and gyro nodes need not load the controller (~1.5 s)
    from gpmpc_ros.core.controller import (CURVATURES, KINDS, MAX_HORIZON, PROPAGATIONS, REFIT_MODES, SCENARIOS,
                                           TUNABLE, ControllerConfig, scenario_config)
    from gpmpc_ros.core.gp import KEEP_RULES, MAX_BUDGET

    preset = scenario_config(scenario, kind)
    # ranges of the numeric TUNABLE parameters (ControllerConfig then checks what they must satisfy together)
    ranges = {'b1': (0.0, 1e6), 'b2': (0.0, 1e6), 'quantile': (0.0, 10.0), 'eta': (0.0, 1e6), 'lam': (0.0, 1e6),
              'alpha': (1e-12, 1e6), 'gp_budget': (1, MAX_BUDGET), 'filter_error_window': (0, 100_000)}

    choices = {'propagation': tuple(PROPAGATIONS), 'gp_keep': KEEP_RULES}

    def tunable(name: str, text: str) -> Spec:
        value = getattr(preset, name)
        # tuples as float lists, as a ROS DOUBLE_ARRAY holds them
        return Spec(name, [float(v) for v in value] if isinstance(value, tuple) else value, text,
                    *ranges.get(name, (None, None)), choices=choices.get(name, ()))

    return table(
        Spec('scenario', 'experiment', 'paper parameter set', choices=SCENARIOS),
        Spec('kind', 'gpmpc', 'controller: GPMPC, nominal-only T-MPC or quadratic-terminal Q-GPMPC', choices=KINDS),
        Spec('y_c', 0.2, 'feature height above the optical axis [m]', 0.01, 5.0),
        Spec('horizon', 20, 'prediction horizon M [steps]', 1, MAX_HORIZON),
        Spec('iterations', 0, 'iLQR iterations C per step (fewer once converged); 0 = the scenario\'s '
             '(experiment 10, table1 the paper\'s 2)', 0, 50),
        Spec('cold_start_iterations', 0, 'iLQR iterations of a solve without a warm start: the first, and the '
             'first after a stop other than at the target (exempt from the deadline); 0 = the scenario\'s '
             '(experiment 50, table1 C)', 0, 500),
        Spec('timeout', 0.25, 'maximum age of feature, heading and odometry before the command is zeroed [s]',
             0.01, 5.0),
        Spec('deadline', 0.0, 'maximum controller step time (GP update + solve), slower steps publish the '
             'fallback [s]; 0 = none', 0.0, 1.0),
        Spec('deadline_fallback', 'tmpc', 'command of a step that missed the deadline: the nominal T-MPC\'s for '
             'the same state, or zero', choices=FALLBACKS),
        Spec('gp_refit', 'background', 'GP hyperparameter refits: in a worker process, off the control path, or '
             'inline (reproducible by gpmpc replay)', choices=REFIT_MODES),
        Spec('gp_refit_every', ControllerConfig.gp_refit_every, 'refit the GP hyperparameters every this many new '
             'points (a refit at 200 points: ~70-150 ms of CPU)', 1, 100000),
        Spec('terminal_hessian', ControllerConfig.terminal_hessian, 'the solver\'s curvature of the Lorentzian '
             'terminal cost', choices=tuple(CURVATURES)),
        Spec('solve_ahead', False, 'answer each feature at once from a solution prepared for its predicted state '
             '(iLQR feedback on the difference), and learn and solve for the next one after the command is out; '
             'false = learn and solve between feature and command, as Algorithm 1'),
        Spec('solve_budget', ControllerConfig.solve_budget, 'wall time into a warm solve by which its iLQR '
             'iterations end: one after the first starts only if, at the pace of the one before, it ends in time '
             '(real time: the iterations the frame leaves room for) [s]; 0 = always C, reproducibly (lock-step, '
             'replay)', 0.0, 1.0),
        Spec('cold_solve_budget', ControllerConfig.cold_solve_budget, 'the same for a cold solve '
             '(cold_start_iterations: the first, and the first after a stop), which the deadline exempts: a '
             '200-point GP loaded from gp_file made 50 cold iterations 0.4-0.8 s, longer than timeout, so each '
             'command was zeroed as it went out and the next solve was cold again [s]; 0 = all '
             'cold_start_iterations (lock-step, replay)', 0.0, 1.0),
        Spec('solver_threads', ControllerConfig.solver_threads, 'threads of a solve: 1 = this node\'s executor '
             'thread only; 2 = its forward passes share each stage\'s GP outputs with a second thread, which also '
             'computes a linearising pass\'s derivatives a stage behind (the same commands, sooner: GPMPC step '
             'median ~12 % lower on 2 cores)', 1, 2),
        Spec('latency_budget', 0.0, 'the same as solve_budget, counted from the image\'s stamp (on this node\'s '
             'clock), so that a frame that arrives late is answered sooner [s]; 0 = none. Both this and '
             'solve_budget apply. For camera stamps on this host\'s clock only: a D435\'s stamps already lag by '
             'its transfer', 0.0, 1.0),
        Spec('ahead_tolerance', ControllerConfig.ahead_tolerance, 'solve_ahead: largest difference between a '
             'measured state and its prediction (any of x_i, y_i, theta [rad], v [m/s], w [rad/s]) that the '
             'feedback answers; beyond it, a full solve', 0.0, 10.0),
        Spec('watchdog_period', 0.05, 'period of the stale-input check [s]', 0.005, 1.0),
        Spec('diagnostics_period', 1.0, 'period of the diagnostics message [s, steady clock]', 0.05, 60.0),
        Spec('wait_for_stamps', False, 'lock-step: act on a feature only once the heading and odometry of its '
             'stamp have arrived (the sim stamps a frame\'s messages alike), so the run does not depend on '
             'arrival order'),
        Spec('gp_file', '', 'learned GP (npz): loaded at start if it exists, saved periodically and on shutdown; '
             'empty = start fresh, save nothing'),
        Spec('gp_save_period', 10.0, 'period of saving the learned GP to gp_file, so that it survives a crash or '
             'SIGKILL [s]; 0 = on shutdown only', 0.0, 3600.0),
        *(tunable(name, text) for name, text in TUNABLE.items()))


def check_controller(values: Mapping[str, Any]) -> None:
    """What controller_node's parameters (all of them, checked one by one) must satisfy together.

    Raises:
        ValueError: naming the parameter.
    """
    if values['latency_budget'] and values['use_sim_time']:
        raise ValueError('parameter latency_budget must be 0 with use_sim_time: an image\'s age in sim time '
                         'says nothing about the wall time its solve may take')
    if values['gp_file'] and values['kind'] == 'tmpc':  # before, ignored without a word
        raise ValueError("parameter gp_file: kind 'tmpc' (T-MPC) has no GP to load or save; leave gp_file empty")


def checked(values: Mapping[str, Any], specs: Mapping[str, Spec], *, node: str) -> dict[str, Value]:
    """Every parameter of `specs` (and rclpy's `RCLPY`), from `values` or its default, as the node `node`
    would take them.

    Raises:
        ValueError: a name none declares (naming what `node` declares), or a value that is not of the
            parameter's type, range or choices (naming the parameter and what it takes).
    """
    specs = {**specs, **RCLPY}
    unknown = sorted(set(values) - set(specs), key=str)
    if unknown:
        raise ValueError(f'unknown parameter(s) {", ".join(map(str, unknown))}; {node} declares: '
                         f'{", ".join(sorted(specs))}')
    return {name: spec.check(values[name]) if name in values else spec.default for name, spec in specs.items()}
