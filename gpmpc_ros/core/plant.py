"""The simulated plant: a 3-D feature point seen by a pinhole camera on a unicycle.

The interaction matrix (eq. 4) is the controller's *model*; this plant never uses it. It integrates
the exact unicycle kinematics (circular arcs at constant velocity over each step) and projects the
3-D point with `camera.project` (eq. 2).

Frames (DESIGN.md §2): world X, Y horizontal, Z up, yaw counter-clockwise; body x forward, y left
(REP-103); the camera sits at the body origin, optical axis horizontal along body x, camera frame
(left, up, forward). World Z = 0 is the optical axis' height.

Actuator chain per channel (`linear` for v, `angular` for w), commanded → actual, in this order:

1. `delay_s`: the command takes effect `delay_s` later (pure delay);
2. `deadband`: |command| < threshold gives 0;
3. `saturation`: clipped to ±max;
4. `accel_limit`: slew-rate limit, |change| ≤ max_accel · dt per update (a velocity smoother);
5. `time_constant_s`: first-order lag v ← v + a (r − v), a = 1 − exp(−dt/τ); at dt = T = 0.05 s and
   τ = T / ln 2 this is the paper's eq. (64) with a = 0.5, exactly;
6. `scale`: true motion = factor × lagged velocity (wheel radius / track width error);
7. `process_noise_std`: white noise on the actual velocity.

`Plant.step` updates the actuator once per step of length dt and holds its output over that step,
which is what eq. (64) describes. `actuator_response` runs the same chain over a whole command
history (the mismatch analyser fits it) in steps that end where a command takes effect and where an
output is asked for, so each command acts from its own stamp; each step is integrated exactly for
its length h (lag gain 1 − exp(−h/τ), slew at most accel_limit · h).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gpmpc_ros.core.camera import project
from gpmpc_ros.core.checks import is_integer, is_real
from gpmpc_ros.core.kernels import njit

# Commands issued at t and looked up at t (no delay) must be found despite float round-off.
_STAMP_TOLERANCE = 1e-9  # [s]
MAX_PERIOD_S = 10.0  # [s] longest control period T, and so longest step
# An initial velocity at scale x saturation (deadband) is at the limit, whatever side of it the product rounds to.
_LIMIT_RTOL = 1e-12


def lag_time_constant(a: float, T: float) -> float:
    """Time constant τ [s] of the discrete lag v ← v + a (r − v) applied every T seconds (eq. 64)."""
    if not 0.0 < a <= 1.0:
        raise ValueError(f'lag gain a must be in (0, 1], got {a}')
    return 0.0 if a == 1.0 else -T / math.log(1.0 - a)


@njit(cache=True)
def lag_gain(time_constant: float, h: float) -> float:
    """Gain a of the discrete lag v <- v + a (r - v) over h [s] of a first-order lag of `time_constant` [s]
    (0: none) to a held input, exactly: 1 - exp(-h / tau); eq. (64) when it is 0.5."""
    return 1.0 if time_constant == 0.0 else 1.0 - math.exp(-h / time_constant)


def _check(name: str, value: Any, *, low: float | None = None, low_open: bool = False,
           high: float | None = None, allow_none: bool = False) -> None:
    """Raise a ValueError naming `name` unless `value` is a finite number in the allowed range."""
    if value is None and allow_none:
        return
    rng = f'{"(" if low_open else "["}{low if low is not None else "-inf"}, {high if high is not None else "inf"}]'
    if allow_none:
        rng += ' or null (no limit)'
    if not is_real(value) or not math.isfinite(value):
        raise ValueError(f'{name} must be a finite number in {rng}, got {value!r}')
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f'{name} must be in {rng}, got {value!r}')
    if high is not None and value > high:
        raise ValueError(f'{name} must be in {rng}, got {value!r}')


def _check_seed(name: str, value: Any) -> None:
    """Raise a ValueError naming `name` unless `value` is a non-negative integer (not a bool)."""
    if not is_integer(value) or value < 0:
        raise ValueError(f'{name} must be a non-negative integer, got {value!r}')


@dataclass
class ActuatorConfig:
    """Effects between the commanded and the actual velocity of one channel (see module docstring)."""

    delay_s: float = 0.0            # [s] pure delay
    deadband: float = 0.0           # [m/s or rad/s] |command| below this gives 0
    saturation: float | None = None  # [m/s or rad/s] max |command|, None = unlimited
    accel_limit: float | None = None  # [m/s² or rad/s²] max |dv/dt|, None = unlimited
    time_constant_s: float = 0.0    # [s] first-order lag τ, 0 = none
    scale: float = 1.0              # true motion / lagged velocity
    process_noise_std: float = 0.0  # [m/s or rad/s] white noise on the actual velocity

    def validate(self, prefix: str) -> None:
        """Raise ValueError naming `prefix.field` for a value out of range."""
        _check(f'{prefix}.delay_s', self.delay_s, low=0.0, high=10.0)
        _check(f'{prefix}.deadband', self.deadband, low=0.0)
        _check(f'{prefix}.saturation', self.saturation, low=0.0, low_open=True, allow_none=True)
        _check(f'{prefix}.accel_limit', self.accel_limit, low=0.0, low_open=True, allow_none=True)
        _check(f'{prefix}.time_constant_s', self.time_constant_s, low=0.0, high=10.0)
        _check(f'{prefix}.scale', self.scale, low=0.0, low_open=True, high=10.0)
        _check(f'{prefix}.process_noise_std', self.process_noise_std, low=0.0)


@dataclass
class SensorConfig:
    """Gyro, wheel odometry and camera imperfections."""

    gyro_bias: float = 0.0              # [rad/s] added to the measured yaw rate
    gyro_scale: float = 1.0             # measured / true yaw rate
    gyro_noise_std: float = 0.0         # [rad/s] per gyro sample (one per step)
    odom_linear_noise_std: float = 0.0  # [m/s] on the odometry forward speed
    odom_angular_noise_std: float = 0.0  # [rad/s] on the odometry yaw rate
    feature_noise_std: float = 0.0      # normalised image units, on x and y
    camera_latency_s: float = 0.0       # [s] age of the image a feature comes from

    def validate(self, prefix: str) -> None:
        """Raise ValueError naming `prefix.field` for a value out of range."""
        _check(f'{prefix}.gyro_bias', self.gyro_bias, low=-1.0, high=1.0)
        _check(f'{prefix}.gyro_scale', self.gyro_scale, low=0.0, low_open=True, high=10.0)
        for name in ('gyro_noise_std', 'odom_linear_noise_std', 'odom_angular_noise_std', 'feature_noise_std'):
            _check(f'{prefix}.{name}', getattr(self, name), low=0.0)
        _check(f'{prefix}.camera_latency_s', self.camera_latency_s, low=0.0, high=2.0)


@dataclass
class BumpConfig:
    """Terrain bumps: Poisson-timed impulsive velocity disturbances with a camera pitch transient."""

    rate_hz: float = 0.0        # [1/s] mean number of bumps per second, 0 = flat floor
    linear: float = 0.05        # [m/s] std of the forward-speed kick during the bump's step
    angular: float = 0.05       # [rad/s] std of the yaw-rate kick during the bump's step
    pitch_rad: float = 0.02     # [rad] std of the camera pitch jolt (shifts image y by about -pitch)
    pitch_decay_s: float = 0.1  # [s] time constant of the pitch transient's decay

    def validate(self, prefix: str) -> None:
        """Raise ValueError naming `prefix.field` for a value out of range."""
        _check(f'{prefix}.rate_hz', self.rate_hz, low=0.0, high=100.0)
        for name in ('linear', 'angular', 'pitch_rad'):
            _check(f'{prefix}.{name}', getattr(self, name), low=0.0)
        _check(f'{prefix}.pitch_decay_s', self.pitch_decay_s, low=0.0, low_open=True)


_SECTIONS = {'linear': ActuatorConfig, 'angular': ActuatorConfig, 'sensors': SensorConfig, 'bumps': BumpConfig}


@dataclass
class PlantConfig:
    """Everything the plant simulates; plain types, so it round-trips through YAML and JSON."""

    T: float = 0.05    # [s] control period, the default step length
    y_c: float = 0.2   # [m] feature height above the optical axis
    linear: ActuatorConfig = field(default_factory=ActuatorConfig)
    angular: ActuatorConfig = field(default_factory=ActuatorConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    bumps: BumpConfig = field(default_factory=BumpConfig)
    seed: int = 0      # noise and bump stream, unless Plant(seed=...) overrides it

    def __post_init__(self) -> None:
        self.validate()
        # numpy scalars held as Python's: to_dict then gives plain YAML and JSON values
        for config in (self, *(getattr(self, name) for name in _SECTIONS)):
            for f in dataclasses.fields(config):
                value = getattr(config, f.name)
                if isinstance(value, np.generic):
                    setattr(config, f.name, value.item())

    def validate(self) -> None:
        """Raise ValueError naming the offending field and its allowed range."""
        _check('PlantConfig.T', self.T, low=0.0, low_open=True, high=MAX_PERIOD_S)
        _check('PlantConfig.y_c', self.y_c, low=0.0, low_open=True)
        _check_seed('PlantConfig.seed', self.seed)
        for name, section in _SECTIONS.items():
            value = getattr(self, name)
            if not isinstance(value, section):
                hint = '; build one from nested mappings with PlantConfig.from_dict' if isinstance(value, dict) else ''
                raise ValueError(f'PlantConfig.{name} must be of type {section.__name__}, got {type(value).__name__}{hint}')
            value.validate(f'PlantConfig.{name}')

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (YAML/JSON friendly)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlantConfig:
        """Inverse of `to_dict`; missing keys take defaults, unknown keys are an error."""
        if not isinstance(data, dict):
            raise ValueError(f'PlantConfig must be a mapping, got {type(data).__name__}')
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key in _SECTIONS:
                kwargs[key] = _section_from_dict(_SECTIONS[key], value, f'PlantConfig.{key}')
            elif key in {f.name for f in dataclasses.fields(cls)}:
                kwargs[key] = value
            else:
                raise ValueError(f'PlantConfig has no field {key!r}; allowed: '
                                 f'{sorted(f.name for f in dataclasses.fields(cls))}')
        return cls(**kwargs)

    @classmethod
    def ideal(cls, **overrides: Any) -> PlantConfig:
        """Actual velocity = command, perfect sensors: what the nominal model (eq. 11) assumes."""
        return cls(**overrides)

    @classmethod
    def table1(cls) -> PlantConfig:
        """The paper's simulation plant: eq. (64) lag (a = 0.5 per T = 0.05 s), noise-free (erratum 8)."""
        T = 0.05  # [s]
        tau = lag_time_constant(0.5, T)  # [s] ≈ 72 ms
        return cls(T=T, linear=ActuatorConfig(time_constant_s=tau), angular=ActuatorConfig(time_constant_s=tau))

    @classmethod
    def experiment(cls) -> PlantConfig:
        """Eq. (64) lag plus small Kobuki-like sensor noise (std ≤ 0.001, DESIGN.md §5 max 0.7 m/s)."""
        T = 0.05  # [s]
        tau = lag_time_constant(0.5, T)  # [s]
        return cls(T=T,
                   linear=ActuatorConfig(time_constant_s=tau, saturation=0.7),
                   angular=ActuatorConfig(time_constant_s=tau),
                   sensors=SensorConfig(gyro_noise_std=0.001, odom_linear_noise_std=0.001,
                                        odom_angular_noise_std=0.001, feature_noise_std=0.0005))


def _section_from_dict(section: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f'{prefix} must be a mapping, got {type(data).__name__}')
    allowed = {f.name for f in dataclasses.fields(section)}
    unknown = set(data) - allowed
    if unknown:
        raise ValueError(f'{prefix} has no field(s) {sorted(unknown)}; allowed: {sorted(allowed)}')
    return section(**data)


# --- the actuator chain, shared by Plant.step and actuator_response ---------------------------------

def held_command(t_cmd: np.ndarray, cmd: np.ndarray, t_query: np.ndarray, *, initial: float) -> np.ndarray:
    """Zero-order hold: the latest command stamped at or before each query time, `initial` before any."""
    t_cmd = np.asarray(t_cmd, dtype=float)
    cmd = np.asarray(cmd, dtype=float)
    idx = np.searchsorted(t_cmd, np.asarray(t_query, dtype=float) + _STAMP_TOLERANCE, side='right') - 1
    # `initial` as the command before the first (index -1): also with no command at all
    return np.concatenate([[float(initial)], cmd])[idx + 1]


@njit(cache=True)
def _actuator_kernel(command: np.ndarray, steps: np.ndarray, deadband: float, saturation: float,
                     accel_limit: float, time_constant: float, limited: float, lagged: float) -> tuple:
    """Deadband → saturation → slew limit → first-order lag over steps of the given lengths [s], each
    step's command held from its start.

    Returns (lagged velocity at the end of each step, slew-limiter state, lag state) so that runs can
    be chained.
    """
    out = np.empty(command.shape[0])
    for i in range(command.shape[0]):
        h = steps[i]
        c = command[i]
        if abs(c) < deadband:
            c = 0.0
        c = min(max(c, -saturation), saturation)
        max_change = accel_limit * h
        limited += min(max(c - limited, -max_change), max_change)
        lagged += lag_gain(time_constant, h) * (limited - lagged)
        out[i] = lagged
    return out, limited, lagged


def _run_channel(channel: ActuatorConfig, delayed_command: np.ndarray, steps: np.ndarray,
                 limited: float, lagged: float) -> tuple[np.ndarray, float, float]:
    """Effects 2-6 on already delayed commands, each held over its step of `steps` [s]; returns
    (actual at the end of each step, limiter state, lag state)."""
    out, limited, lagged = _actuator_kernel(
        np.ascontiguousarray(delayed_command, dtype=float), np.ascontiguousarray(steps, dtype=float),
        float(channel.deadband), math.inf if channel.saturation is None else float(channel.saturation),
        math.inf if channel.accel_limit is None else float(channel.accel_limit),
        float(channel.time_constant_s), float(limited), float(lagged))
    return channel.scale * out, limited, lagged


def actuator_response(t_cmd: np.ndarray, cmd: np.ndarray, t_out: np.ndarray, channel: ActuatorConfig, *,
                      dt: float, initial: float = 0.0) -> np.ndarray:
    """Actual velocity of one channel at `t_out` for commands `cmd` stamped `t_cmd` (no process noise).

    From the first command (or first output time) on, the chain runs in steps that end at every
    delayed command stamp t_cmd + delay_s and at every output time, and at least every `dt` when an
    accel_limit feeds a lag: each command takes effect at its own stamp, an effect-free channel
    returns the held command exactly, and a lag alone is exact in continuous time. The value
    returned for t is the one in effect just before t (what odometry measured over the interval
    ending at t): the state at the end of the step ending at t. Before the first command the
    channel rests on the command `initial` (actual velocity scale × initial).

    Args:
        t_cmd: (n,) non-decreasing command stamps [s] (of equal stamps the last command holds).
        cmd: (n,) commanded velocities, finite.
        t_out: (m,) non-decreasing query stamps [s].
        channel: the effects to apply.
        dt: longest step [s] of an accel_limit feeding a lag (which sees the limited command as
            held over each step); nothing else depends on it. With commands and outputs every T and
            dt = T this is `Plant.step`, and eq. (64) for a = 1 − exp(−T/τ).
        initial: command in effect, at rest, before the first one.

    Raises:
        ValueError: naming the argument, for a non-finite value or decreasing stamps.
    """
    t_cmd = np.asarray(t_cmd, dtype=float)
    cmd = np.asarray(cmd, dtype=float)
    t_out = np.asarray(t_out, dtype=float)
    if t_cmd.shape != cmd.shape or t_cmd.ndim != 1:
        raise ValueError(f't_cmd and cmd must be 1-D of equal length, got {t_cmd.shape} and {cmd.shape}')
    # Unsorted stamps gave wrong values without a word, and one NaN command every later output NaN.
    for name, values in (('t_cmd', t_cmd), ('cmd', cmd), ('t_out', t_out), ('initial', np.asarray(initial, float))):
        if not np.all(np.isfinite(values)):
            raise ValueError(f'{name} must be finite, got {np.asarray(values).tolist()}')
    for name, stamps in (('t_cmd', t_cmd), ('t_out', t_out)):
        if stamps.ndim != 1 or np.any(np.diff(stamps) < 0.0):
            raise ValueError(f'{name} must be 1-D and non-decreasing [s]')
    _check('dt', float(dt), low=0.0, low_open=True, high=MAX_PERIOD_S)
    if t_out.size == 0:
        return np.empty(0)
    t0 = min(t_cmd[0], t_out[0]) if t_cmd.size else t_out[0]
    t_effect = t_cmd + channel.delay_s
    # Each effect alone is exact over a step of any length; a lag fed by a slew limiter's ramp is not.
    slew_into_lag = channel.accel_limit is not None and channel.time_constant_s > 0.0
    n_grid = max(int(math.ceil((t_out[-1] - t0) / dt - _STAMP_TOLERANCE)), 1) if slew_into_lag else 1
    ends = np.unique(np.concatenate([t0 + dt * np.arange(n_grid),
                                     t_effect[(t_effect > t0) & (t_effect < t_out[-1])], t_out]))
    delayed = held_command(t_cmd, cmd, ends[:-1] - channel.delay_s, initial=initial)
    actual, _, _ = _run_channel(channel, delayed, np.diff(ends), initial, initial)
    # Every output time is a step end (up to the tolerance); at ends[0] the channel is still at rest.
    at_ends = np.concatenate([[channel.scale * initial], actual])
    return at_ends[np.searchsorted(ends, t_out - _STAMP_TOLERANCE, side='left')]


# --- the plant ------------------------------------------------------------------------------------

def sustaining_command(channel: ActuatorConfig, actual: float, index: int) -> float:
    """The command that, held, keeps the actual velocity `actual` = o0[index] through `channel`'s chain.

    Raises:
        ValueError: naming o0[index] and the limit, when no command does: beyond scale x saturation, or
            non-zero inside scale x deadband (the plant would start at a velocity it then jumps from).
    """
    name, symbol, unit = ('linear', 'v0', 'm/s') if index == 3 else ('angular', 'w0', 'rad/s')
    what = f'o0[{index}] ({symbol}) = {actual:g} {unit}: no command sustains it: PlantConfig.{name}'
    saturation = math.inf if channel.saturation is None else channel.saturation
    command = actual / channel.scale
    if abs(command) > saturation * (1.0 + _LIMIT_RTOL):
        raise ValueError(f'{what}.saturation = {saturation:g} clips every command, so |{symbol}| <= '
                         f'scale * saturation = {channel.scale * saturation:g} {unit}')
    if 0.0 < abs(command) < channel.deadband * (1.0 - _LIMIT_RTOL):
        raise ValueError(f'{what}.deadband = {channel.deadband:g} zeroes every smaller command, so {symbol} = 0 '
                         f'or |{symbol}| >= scale * deadband = {channel.scale * channel.deadband:g} {unit}')
    # a start at a limit, rounded to either side of it, held there (inside the deadband it would be zeroed)
    return math.copysign(min(max(abs(command), channel.deadband), saturation), command) if command else command


class Plant:
    """A feature point seen by a camera on a unicycle robot, stepped by desired velocities.

    Args:
        config: what to simulate.
        o0: [x0, y0, theta0, v0, w0] in the paper's convention; the feature sits at depth
            Z0 = y_c / y0 and lateral offset X0 = x0 Z0 from the robot's initial pose of yaw theta0;
            v0, w0 are the actual velocities already in effect.
        seed: noise and bump stream, a non-negative integer; None takes `config.seed`.
    """

    def __init__(self, config: PlantConfig, o0: np.ndarray, seed: int | None = None) -> None:
        config.validate()
        o0 = np.asarray(o0, dtype=float)
        if o0.shape != (5,) or not np.all(np.isfinite(o0)):
            raise ValueError(f'o0 must be 5 finite numbers [x, y, theta, v, w], got {o0!r}')
        if o0[1] <= 0.0:
            raise ValueError(f'o0[1] (image y) must be > 0 so that the feature lies ahead, got {o0[1]}')
        if seed is not None:
            _check_seed('seed', seed)
        self.config = config
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        depth = config.y_c / o0[1]  # [m]
        lateral = o0[0] * depth     # [m], camera x is body y (left)
        c, s = math.cos(o0[2]), math.sin(o0[2])
        self._feature_world = np.array([c * depth - s * lateral, s * depth + c * lateral, config.y_c])
        self._pose = np.array([0.0, 0.0, o0[2]])
        self._time = 0.0
        self._pitch = 0.0  # [rad] camera pitch transient from bumps
        # Per channel: command history (stamp, value), slew-limiter state, lag state. The channel
        # starts at rest on the command that sustains v0 (w0), in effect since forever.
        rest = {name: sustaining_command(getattr(config, name), o0[index], index)
                for name, index in (('linear', 3), ('angular', 4))}
        self._commands = {name: ([-math.inf], [value]) for name, value in rest.items()}
        self._limited = dict(rest)
        self._lagged = dict(rest)
        self._actual = np.array(o0[3:5])
        self._heading_measured = o0[2]
        self._feature_history: list[tuple[float, np.ndarray]] = [(0.0, self._true_feature())]
        self._measure(dt=0.0)

    # ---- state ----
    @property
    def pose(self) -> np.ndarray:
        """World [X, Y, yaw] of the robot [m, m, rad]."""
        return self._pose.copy()

    @property
    def time(self) -> float:
        """Simulated time since the start [s]."""
        return self._time

    @property
    def feature_world(self) -> np.ndarray:
        """The feature point in world coordinates (X, Y, Z up) [m]."""
        return self._feature_world.copy()

    def points_in_camera(self, points_world: np.ndarray) -> np.ndarray:
        """Camera-frame (left, up, forward) coordinates [m] of (n, 3) world points, bump pitch included."""
        p = np.atleast_2d(np.asarray(points_world, dtype=float)) - np.array([self._pose[0], self._pose[1], 0.0])
        c, s = math.cos(self._pose[2]), math.sin(self._pose[2])
        forward = c * p[:, 0] + s * p[:, 1]
        left = -s * p[:, 0] + c * p[:, 1]
        up = p[:, 2]
        # A camera pitched nose-up by δ sees points rotated down by δ about its left axis.
        cp, sp = math.cos(self._pitch), math.sin(self._pitch)
        return np.stack([left, cp * up - sp * forward, sp * up + cp * forward], axis=1)

    def _true_feature(self) -> np.ndarray:
        point = self.points_in_camera(self._feature_world)[0]
        # Projecting a point behind the camera would give a mirrored, plausible-looking image.
        return project(point) if point[2] > 0.0 else np.full(2, np.nan)

    # ---- observations ----
    def true_observation(self) -> np.ndarray:
        """Noise-free o_k = [x, y, yaw, v_{k-1}, w_{k-1}] (actual velocities of the last step).

        x and y are NaN while the feature is at or behind the camera (depth <= 0): it is not seen.
        """
        return np.concatenate([self._true_feature(), [self._pose[2]], self._actual])

    def observe(self) -> np.ndarray:
        """Measured o_k: delayed noisy feature, gyro-integrated heading, odometry velocities.

        The feature's x and y are NaN when the image they come from did not see it (depth <= 0 then).
        """
        return np.concatenate([self._feature_measured, [self._heading_measured], self._odom])

    def imu_rate(self) -> float:
        """Gyro yaw rate [rad/s] over the last step (bias, scale and noise included)."""
        return self._gyro

    def odom_velocity(self) -> np.ndarray:
        """Wheel-odometry [v, w] [m/s, rad/s] over the last step (noise included)."""
        return self._odom.copy()

    # ---- dynamics ----
    def step(self, u: np.ndarray, dt: float | None = None) -> np.ndarray:
        """Apply desired u = [v_d, w_d] for dt (default config.T) seconds; return `observe()`."""
        u = np.asarray(u, dtype=float)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f'u must be 2 finite numbers [v_d, w_d], got {u!r}')
        dt = self.config.T if dt is None else float(dt)
        _check('dt', dt, low=0.0, low_open=True, high=MAX_PERIOD_S)
        cfg = self.config
        actual = np.empty(2)
        for i, (name, channel) in enumerate((('linear', cfg.linear), ('angular', cfg.angular))):
            stamps, values = self._commands[name]
            stamps.append(self._time)
            values.append(u[i])
            delayed = held_command(np.array(stamps), np.array(values), np.array([self._time - channel.delay_s]),
                                   initial=values[0])
            out, self._limited[name], self._lagged[name] = _run_channel(
                channel, delayed, np.array([dt]), self._limited[name], self._lagged[name])
            actual[i] = out[0] + channel.process_noise_std * self._rng.standard_normal()
            self._forget_old_commands(stamps, values, self._time - channel.delay_s)
        actual += self._bump(dt)
        self._actual = actual
        self._integrate(actual, dt)
        self._time += dt
        self._feature_history.append((self._time, self._true_feature()))
        self._measure(dt)
        return self.observe()

    @staticmethod
    def _forget_old_commands(stamps: list[float], values: list[float], t_lookup: float) -> None:
        # Keep the command in effect at t_lookup and everything after it.
        while len(stamps) > 1 and stamps[1] <= t_lookup + _STAMP_TOLERANCE:
            del stamps[0], values[0]

    def _bump(self, dt: float) -> np.ndarray:
        bumps = self.config.bumps
        self._pitch *= math.exp(-dt / bumps.pitch_decay_s)
        if bumps.rate_hz == 0.0 or self._rng.random() >= 1.0 - math.exp(-bumps.rate_hz * dt):
            return np.zeros(2)
        self._pitch += bumps.pitch_rad * self._rng.standard_normal()
        return np.array([bumps.linear, bumps.angular]) * self._rng.standard_normal(2)

    def _integrate(self, actual: np.ndarray, dt: float) -> None:
        """Exact unicycle arc at constant (v, w): chord of length v dt sinc(w dt / 2) along the mean heading."""
        v, w = actual
        dyaw = w * dt
        chord = v * dt * np.sinc(dyaw / (2.0 * math.pi))  # np.sinc(x) = sin(πx)/(πx)
        mid = self._pose[2] + 0.5 * dyaw
        self._pose += [chord * math.cos(mid), chord * math.sin(mid), dyaw]

    def _measure(self, dt: float) -> None:
        """Sample the sensors for the step just taken (dt = 0 at the start: nothing integrated yet)."""
        s = self.config.sensors
        self._gyro = s.gyro_scale * self._actual[1] + s.gyro_bias + s.gyro_noise_std * self._rng.standard_normal()
        self._heading_measured += self._gyro * dt
        self._odom = self._actual + np.array([s.odom_linear_noise_std, s.odom_angular_noise_std]) \
            * self._rng.standard_normal(2)
        self._feature_measured = self._delayed_feature(self._time - s.camera_latency_s) \
            + s.feature_noise_std * self._rng.standard_normal(2)

    def _delayed_feature(self, t: float) -> np.ndarray:
        """True feature at time t, linearly interpolated in the history (held before the start)."""
        history = self._feature_history
        while len(history) > 2 and history[1][0] <= t:
            history.pop(0)
        stamps = np.array([h[0] for h in history])
        values = np.array([h[1] for h in history])
        return np.array([np.interp(t, stamps, values[:, j]) for j in range(2)])
