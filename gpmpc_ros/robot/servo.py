"""The controller node's logic without ROS: assemble o_k, run the controller, apply the safety rules.

`controller_node` and `gpmpc replay` both drive a `Servo`, so a recording replays through exactly
what ran on the robot. Times are the receiving clock's [s] (sim time in the lock-step loop); header
stamps [ns] are the robot's, compared only with each other.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from gpmpc_ros.analysis.stats import percentiles
from gpmpc_ros.core.controller import Controller
from gpmpc_ros.io.messages import NS_PER_S, clock_jumped
from gpmpc_ros.robot.heading import MAX_RATE

WARM_UP_STEPS = 4   # a two-point GP evicts at the fourth step (it learns from the second on)

#: Half-width of the published band: 95 % of a Gaussian lies within 1.96 standard deviations.
BAND_Z = 1.96

#: Largest |x_i|, |y_i| of a feature: tan 84°, the edge of a 168° field of view, wider than any camera
#: the pinhole model fits (a D435's colour camera: |x_i| <= 0.54, |y_i| <= 0.40). Beyond it the feature
#: is a bad message: one at 1e300, acted on and learnt, left every later command zero.
MAX_IMAGE_COORDINATE = 10.0
#: Largest |θ| [rad]: ten turns. The gyro starts within ±2π (`initial_heading`) and servoing keeps the
#: tag in view, so a heading this far out is a gyro fault or a bad message (one of 1e12 left the
#: controller failing on every later frame).
MAX_HEADING = 20.0 * math.pi
#: Largest |v| [m/s] of odometry: far beyond any base this controller drives (TurtleBot2: 0.7 m/s).
#: |w| is bounded by the gyro's `MAX_RATE`.
MAX_SPEED = 10.0
#: Statuses of a zero command that answers a fault (a bad input, a failed step), not the loop's state.
FAULTS = frozenset({'non-finite state', 'implausible state', 'controller failed', 'non-finite command'})


@dataclass(frozen=True)
class Command:
    """One published velocity command and why it is what it is."""

    u: np.ndarray  # (2,) [v_d m/s, w_d rad/s]
    status: str    # 'servoing', 'reached', or why the command is zero


@dataclass
class ServoCounters:
    """Running totals, reported on diagnostics."""

    steps: int = 0
    zero_commands: int = 0
    deadline_misses: int = 0      # steps slower than the deadline
    deadline_fallbacks: int = 0   # of which answered by the fallback controller (the rest: zero)
    step_ms_max: float = 0.0      # [ms] slowest controller step (GP update + solve, or the feedback)
    ahead: int = 0                # steps answered by the solution prepared ahead (solve_ahead)
    prepare_ms_max: float = 0.0   # [ms] slowest preparation (GP update + solve for the next state)
    last_status: str = 'waiting'
    by_status: dict[str, int] = field(default_factory=dict)


ZERO = np.zeros(2)


def status_kind(status: str) -> str:
    """A status without its details: 'deadline fallback (31.2 ms)' -> 'deadline fallback'."""
    return status.split(' (')[0]


def implausible(o: np.ndarray) -> str | None:
    """Why the finite o = [x_i, y_i, θ, v, w] cannot be a measurement (a bound exceeded), or None."""
    limits = (('feature x_i', MAX_IMAGE_COORDINATE, ' (tan 84°: no camera sees that far out)'),
              ('feature y_i', MAX_IMAGE_COORDINATE, ' (tan 84°: no camera sees that far out)'),
              ('heading', MAX_HEADING, ' rad (ten turns)'), ('odometry v', MAX_SPEED, ' m/s'),
              ('odometry w', MAX_RATE, ' rad/s'))
    for value, (name, limit, suffix) in zip(o, limits):
        if abs(value) > limit:
            return f'{name} = {value:.6g} beyond ±{limit:g}{suffix}'
    return None


class ClockWatch:
    """Whether a simulated clock (use_sim_time) runs, judged on a wall clock.

    Inputs' ages are measured on the node's clock; when /clock never came or stopped, no input ever
    grows old, and the node's watchdog timer, on that clock too, never fires: the base kept the last
    command, and features kept being answered on a dead gyro's heading. A lock-step sim holds its clock
    while it waits for the answer to a frame, so the stall counts from the later of the clock's last
    advance and the last command; and a feature stamped further ahead of the clock than the inputs'
    timeout shows a stopped clock while features still come (in lock-step a feature can be ahead of
    the clock's update by one frame).
    """

    def __init__(self, *, stall_s: float, ahead_s: float) -> None:
        """Args:
            stall_s: wall time [s] without an advance after which the clock counts as stopped.
            ahead_s: how far [s] a feature's stamp may be ahead of the clock.
        """
        self.stall_s = stall_s
        self.ahead_s = ahead_s
        self._last_ns: int | None = None   # [ns] the clock at its last advance
        self._since: float | None = None   # [s wall] its last advance or the last command

    def commanded(self, wall: float) -> None:
        """A command went out at wall time `wall` [s]: the sim it answers may hold its clock till then."""
        self._since = wall if self._since is None else max(self._since, wall)

    def stalled(self, clock_ns: int, wall: float, *, stamp_ns: int | None = None) -> str | None:
        """Why the clock, reading `clock_ns` at wall time `wall` [s], cannot time the inputs (of a
        feature stamped `stamp_ns`), or None."""
        if clock_ns == 0:
            return 'no /clock yet (use_sim_time)'
        if stamp_ns is not None and stamp_ns - clock_ns > self.ahead_s * 1e9:
            ahead = (stamp_ns - clock_ns) * 1e-9
            return f'feature stamped {ahead:.3f} s after the clock (use_sim_time: /clock stopped?)'
        if clock_ns != self._last_ns or self._since is None:
            self._last_ns, self._since = clock_ns, wall
            return None
        if wall - self._since > self.stall_s:
            return f'/clock stopped {wall - self._since:.1f} s ago (use_sim_time)'
        return None


class Servo:
    """Latest feature, heading and odometry → o_k = [x, y, θ, v, w] → controller → command.

    Safety: no feature, heading or odometry for longer than `timeout_s`, inputs whose header stamps
    lie further apart than that (`stamps_apart`), a non-finite value, or one no measurement can have
    (`implausible`), gives a zero command, and the state never reaches the controller; so does the
    target within the controller's goal tolerance. A step slower than `deadline_s` (the controller's
    own `step_ms`) publishes the `fallback` controller's command for that state instead, or zero
    without one. After any command that is not the
    controller's own, the controller forgets its last transition (it did not happen as planned) and
    its warm start, but keeps its GP. After a zero command (the base at rest or stopping), its next
    solve is a cold one of `cold_start_iterations`, which no deadline applies to; after a fallback
    command it is one of C iterations, under the deadline.

    With `solve_ahead`, a command is the controller's `act` (feedback on the solution prepared for
    this state) and `after_command`, called once the command is out, does the learning and solving.
    """

    def __init__(self, controller: Controller, *, fallback: Controller | None = None,
                 timeout_s: float = 0.25, deadline_s: float = 0.0, solve_ahead: bool = False) -> None:
        """Args:
            controller: the GPMPC (or T-MPC, Q-GPMPC) controller.
            fallback: a fast controller (T-MPC) for steps that miss the deadline; None = zero.
            timeout_s: maximum age of each input [s].
            deadline_s: maximum controller step time [s], 0 = no deadline.
            solve_ahead: answer each feature from a solution prepared for it (`Controller.act`).
        """
        self.controller = controller
        self.fallback = fallback
        self.solve_ahead = bool(solve_ahead)
        if timeout_s <= 0.0 or deadline_s < 0.0:
            raise ValueError(f'timeout_s must be > 0 and deadline_s >= 0, got {timeout_s}, {deadline_s}')
        self.timeout_s = timeout_s
        self.deadline_s = deadline_s
        self.counters = ServoCounters()
        self.last_state: np.ndarray | None = None
        self._heading: tuple[float, float] | None = None   # (receive time [s], θ [rad])
        self._odom: tuple[float, float, float] | None = None  # (receive time [s], v, w)
        self._first_stamps: dict[str, int | None] = {}  # [ns] stamp of each input stream's first message
        self._stamps: dict[str, int | None] = {}  # [ns] stamp of each input stream's latest message
        self._feature_time: float | None = None
        self._feature_stamp = -1  # [ns] of the last frame acted on
        self._chained = False           # the last command was the controller's own
        self._fallback_chained = False  # ... the fallback's own
        self._resting = False           # the last command was zero because the target was reached

    def warm_up(self) -> None:
        """One step of each controller at o*, then forgotten: the compiled kernels load now, not in the
        first control step (1.6-2.3 s). The node and `gpmpc replay` both call it, so both run the
        same sequence of solves.

        A throwaway GPMPC with a two-point budget also learns three transitions, so that the GP's
        add and eviction kernels load now too: with empty numba caches the first eviction, ~7 s into
        a run, compiled inside a control step (one of 2.3 s seen), during which the single-threaded
        node could not stop the base.
        """
        for controller in filter(None, (self.controller, self.fallback)):
            controller.step(np.asarray(controller.config.o_star, dtype=float))
            controller.prepare()   # learns nothing after a `step`
            controller.reset(keep_gp=True)
        if self.controller.gp is not None:
            # Three points never make a refit of WARM_UP_STEPS due: no fit, no worker process.
            scratch = Controller(replace(self.controller.config, gp_budget=2, gp_refit='inline',
                                         gp_refit_every=WARM_UP_STEPS))
            o = np.asarray(scratch.config.o_star, dtype=float)
            for k in range(WARM_UP_STEPS):
                scratch.step(o + 1e-3 * k)

    def new_frame(self, stamp_ns: int) -> bool:
        """Whether a feature stamped `stamp_ns` is newer than the last one acted on (then it is the last).

        A resent or reordered frame is not acted on twice: the controller would learn a transition
        of zero length. A stamp more than `CLOCK_JUMP_NS` older is a restarted clock and is new.
        """
        if stamp_ns <= self._feature_stamp and not clock_jumped(stamp_ns, self._feature_stamp):
            return False
        self._feature_stamp = stamp_ns
        return True

    def on_heading(self, now: float, theta: float, *, stamp_ns: int | None = None) -> None:
        """Latest heading θ [rad] (NaN: unknown, e.g. the gyro calibrating) received at `now` [s], stamped
        `stamp_ns` (None: not known)."""
        if math.isfinite(theta):
            self._first_stamps.setdefault('heading', stamp_ns)
        self._heading = (now, theta)
        self._stamps['heading'] = stamp_ns

    def on_odom(self, now: float, v: float, w: float, *, stamp_ns: int | None = None) -> None:
        """Latest actual velocities [m/s, rad/s] received at `now` [s], stamped `stamp_ns`."""
        self._first_stamps.setdefault('odometry', stamp_ns)
        self._odom = (now, v, w)
        self._stamps['odometry'] = stamp_ns

    def _starting(self) -> str | None:
        """Why the frame being acted on cannot use a stream yet: its first message is of this very frame.

        The gyro's first heading (the end of its still period) and the frame's feature come from two
        processes, in either order; used from the next frame on, it gives the same command either
        way, so a lock-step recording replays to what the run published.
        """
        for name, first in self._first_stamps.items():
            if first == self._feature_stamp:
                return f'no {name} yet'
        return None

    def stale(self, now: float) -> str | None:
        """Why the inputs cannot be trusted at `now` [s], or None if all are fresh.

        An input received after `now` came before the clock jumped back (a restarted sim or bag): its
        age is unknown, and taken as fresh it held the base moving until the clock caught up again.
        """
        for name, received in (('feature', self._feature_time),
                               ('heading', None if self._heading is None else self._heading[0]),
                               ('odometry', None if self._odom is None else self._odom[0])):
            if received is None:
                return f'no {name} yet'
            if now < received:
                return f'{name} received {received - now:.3f} s after now (the clock jumped back)'
            if now - received > self.timeout_s:
                return f'{name} older than {self.timeout_s:.3f} s'
        return None

    def stamps_apart(self) -> str | None:
        """Why the frame being acted on (`new_frame`) and the latest heading and odometry are not of one
        moment by their header stamps (more than `timeout_s` apart), or None.

        A receive time misses how long a message waited in a queue: after a 1.6 s stall of the controller
        with the gyro dead, the queued headings, received "now", were 1.5-1.8 s older than the frames
        they were servoed on; and frames stamped 2 s late were servoed on. Stamps of the robot's streams
        are compared with each other, never with this host's clock (the controller may run on another
        host). Stamped on receipt (kobuki's odometry and IMU), heading and odometry lead the camera's
        exposure stamps by the image's transfer, tens of ms. A stream without stamps (0 or None) is
        judged by its receive time only.
        """
        frame = self._feature_stamp
        if frame <= 0:
            return None
        for name in ('heading', 'odometry'):
            stamp = self._stamps.get(name)
            if stamp is None or stamp <= 0:
                continue
            older, newer = (name, 'feature') if stamp < frame else ('feature', name)
            apart_s = abs(frame - stamp) / NS_PER_S
            if apart_s > self.timeout_s:
                return f'{older} stamped more than {self.timeout_s:.3f} s before the {newer} ({apart_s:.3f} s)'
        return None

    def inputs_behind(self, stamp_ns: int) -> bool:
        """Whether a heading or odometry stream seen before has not yet reached `stamp_ns` [ns], a feature's
        stamp (lock-step: that frame's heading or odometry is still on its way).

        A stream not seen yet (the gyro's still period) is not waited for: its absence stops the base.
        """
        return any(stamp is not None and 0 <= stamp < stamp_ns for stamp in self._stamps.values())

    def on_feature(self, now: float, x: float, y: float, *, deadline: float | None = None) -> Command:
        """One control step for the feature (x, y) received at `now` [s], of the frame last passed to
        `new_frame`; `deadline` as for `Controller.step`."""
        self._feature_time = now
        o, reason = self._state(now, x, y)
        if reason is not None:
            return self._command(ZERO, reason)
        try:
            u = self._control(o, deadline=deadline)
        except ValueError as exc:  # a state the solver cannot take (e.g. huge values): stop, stay alive
            return self._command(ZERO, f'controller failed ({exc})')
        return self._within_deadline(u, o)

    def _state(self, now: float, x: float, y: float) -> tuple[np.ndarray | None, str | None]:
        """o_k = [x, y, θ, v, w] of this frame, or why there is none to control from (the command is then zero)."""
        reason = self.stale(now) or self.stamps_apart() or self._starting()
        if reason is not None:
            return None, reason
        o = np.array([x, y, self._heading[1], self._odom[1], self._odom[2]])
        if not np.all(np.isfinite(o)):
            return None, 'non-finite state'
        reason = implausible(o)
        if reason is not None:
            return None, f'implausible state ({reason})'
        self.last_state = o
        if self.controller.config.goal_reached(o):
            return None, 'reached'
        return o, None

    def _control(self, o: np.ndarray, *, deadline: float | None) -> np.ndarray:
        """The controller's input for o (a step, or with solve_ahead its `act`), counted."""
        if not self._chained:
            # After a fallback the base is moving, and after a rest at the target zero inputs are nearly
            # the plan: no long cold solve (and no deadline exemption). Cold ones after a rest had held
            # real-time commands up to ~300 ms while the error hovered at the tolerance's edge.
            self.controller.reset(keep_gp=True, cold=not (self._fallback_chained or self._resting))
        act = self.controller.act if self.solve_ahead else self.controller.step
        u = np.asarray(act(o, background=False, deadline=deadline), dtype=float)  # refits: after_command
        c = self.counters
        c.steps += 1
        c.ahead += bool(self.solve_ahead and self.controller.stats.get('ahead'))
        c.step_ms_max = max(c.step_ms_max, self.controller.stats['step_ms'])
        return u

    def _within_deadline(self, u: np.ndarray, o: np.ndarray) -> Command:
        """The command for the controller's input u at o: u itself, or for a step slower than the deadline the
        fallback's input (zero without a fallback). A cold solve (the first after a stop) may take longer:
        the base is at rest or stopping."""
        step_ms = self.controller.stats['step_ms']
        if not self.deadline_s or step_ms <= 1e3 * self.deadline_s or self.controller.stats.get('cold'):
            return self._command(u, 'servoing')
        self.counters.deadline_misses += 1
        if self.fallback is None:
            return self._command(ZERO, f'deadline missed ({step_ms:.1f} ms)')
        if not self._fallback_chained:
            self.fallback.reset()
        self.counters.deadline_fallbacks += 1
        return self._command(np.asarray(self.fallback.step(o), dtype=float),
                             f'deadline fallback ({step_ms:.1f} ms)')

    def finished(self, command: Command, now: float) -> Command:
        """The command of a step that ended at `now` [s]: zero if its inputs went stale during the step.

        Such a command answers a state too old to act on (50 cold iterations with a loaded 200-point GP took
        0.4-0.8 s on a busy robot). On message time (a replay) no time passes during a step.
        """
        late = self.stale(now)
        if late is not None and np.any(command.u):
            return self.stop(f'step ended with its {late}')
        return command

    def after_command(self) -> None:
        """Once a command is out: with solve_ahead, learn and solve for the next state
        (`Controller.prepare`); then start or adopt a background GP refit (steps never do)."""
        if self.solve_ahead and self._chained:
            try:
                self.controller.prepare()
            except ValueError:  # as in on_feature: the next step then solves in full
                self.controller.reset(keep_gp=True)
            else:
                c = self.counters
                c.prepare_ms_max = max(c.prepare_ms_max, self.controller.stats.get('prepare_ms', 0.0))
        self.controller.manage_refits()

    def stop(self, reason: str) -> Command:
        """A zero command for `reason`, as for stale inputs (the next step starts afresh)."""
        return self._command(ZERO, reason)

    def watchdog(self, now: float) -> Command | None:
        """A zero command if the inputs went stale at `now` [s], else None (keep the last command)."""
        reason = self.stale(now)
        return None if reason is None else self._command(ZERO, reason)

    def _command(self, u: np.ndarray, status: str) -> Command:
        if not np.all(np.isfinite(u)) or u.shape != (2,):
            u, status = ZERO, 'non-finite command'
        c = self.counters
        c.last_status = status
        key = status_kind(status)
        c.by_status[key] = c.by_status.get(key, 0) + 1
        self._chained = status == 'servoing'
        self._fallback_chained = key == 'deadline fallback'
        self._resting = key == 'reached'
        if not (self._chained or self._fallback_chained):
            c.zero_commands += 1
        return Command(u=u.copy(), status=status)


class LatencyWindow:
    """The last `size` latencies [ms] and their percentiles: bounded, for a node that runs for hours."""

    def __init__(self, size: int = 10_000) -> None:
        self._values: deque[float] = deque(maxlen=size)

    def add(self, ms: float) -> None:
        """Add one latency [ms]; the oldest goes once `size` are held."""
        self._values.append(ms)

    def percentiles(self) -> dict[str, float]:
        """n, p50, p95, p99 and max [ms] (NaN before the first sample)."""
        return percentiles(self._values, empty=math.nan)

#: diagnostic_msgs/DiagnosticStatus's levels.
OK, WARN, ERROR = 0, 1, 2


def diagnostic_level(servo: Servo, *, stalled: str | None, new_misses: int) -> tuple[int, str]:
    """(level, message) of the controller's diagnostics: ERROR while a stopped clock (`stalled`, why) or a
    fault (`FAULTS`) stops the base, whatever else happened; WARN while steps miss the deadline (`new_misses`
    since the last report) or the base is stopped for another reason; OK while servoing or at the target."""
    status = servo.counters.last_status
    if stalled is not None:
        return ERROR, stalled
    if status_kind(status) in FAULTS:   # before the misses: with a 25 ms deadline some miss in most periods
        return ERROR, status
    if new_misses:
        return WARN, f'{new_misses} step(s) missed the {1e3 * servo.deadline_s:.0f} ms deadline'
    return (OK if status in ('servoing', 'reached') else WARN), status


def diagnostic_values(servo: Servo, *, step_ms: LatencyWindow, step_cpu_ms: LatencyWindow,
                      image_to_twist_ms: LatencyWindow, image_to_twist_servoing_ms: LatencyWindow) -> dict[str, str]:
    """The controller's diagnostics as key -> text: the last step's figures, the counters, and the percentiles of
    the step times (p50, p99) and of the image -> cmd_vel latencies (all, and of the controller's own commands)."""
    counters, stats = servo.counters, servo.controller.stats
    nan = float('nan')
    values = {
        'status': counters.last_status,
        'solve_ms': f'{stats.get("solve_ms", nan):.3f}',
        'step_ms': f'{stats.get("step_ms", nan):.3f}',
        'step_ms_max': f'{counters.step_ms_max:.3f}',
        'gp_size': str(stats.get('gp_size', 0)),
        'skipped_transitions': str(stats.get('skipped_transitions', 0)),
        'iterations': str(stats.get('iterations', 0)),
        'cost': f'{stats.get("cost", nan):.6g}',
        'steps': str(counters.steps),
        'zero_commands': str(counters.zero_commands),
        'deadline_misses': str(counters.deadline_misses),
        'deadline_fallbacks': str(counters.deadline_fallbacks),
        'ahead': str(counters.ahead),
        'prepare_ms': f'{stats.get("prepare_ms", nan):.3f}',
        'prepare_ms_max': f'{counters.prepare_ms_max:.3f}',
        'visibility': str(stats.get('visibility', '')),
        'visibility_margin': str(np.round(stats.get('visibility_margin', []), 5).tolist()),
    }
    for name, window in (('step_ms', step_ms), ('step_cpu_ms', step_cpu_ms)):
        values.update({f'{name}_{k}': f'{v:.3f}' for k, v in window.percentiles().items() if k in ('p50', 'p99')})
    for name, window in (('image_to_twist_ms', image_to_twist_ms),
                         ('image_to_twist_servoing_ms', image_to_twist_servoing_ms)):
        values.update({f'{name}_{k}': str(v) if k == 'n' else f'{v:.3f}' for k, v in window.percentiles().items()})
    values['state'] = str(None if servo.last_state is None else np.round(servo.last_state, 5).tolist())
    return values

def prediction_bands(mean: np.ndarray, std: np.ndarray, z: float = BAND_Z) -> np.ndarray:
    """(3, M+1, 5) stack of mean, mean − z·std, mean + z·std of a predicted horizon."""
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    return np.stack([mean, mean - z * std, mean + z * std])

