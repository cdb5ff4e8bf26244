"""The library of candidate effects the mismatch analyser tests, and how each maps onto a PlantConfig.

Every candidate has one parameter, searched on a grid and refined by a bounded scalar minimiser.
The names and channels are the issue's vocabulary; `bumps` are detected, reported and masked,
never fitted (see `mismatch.detect_bumps`).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from gpmpc_ros.core.plant import PlantConfig, lag_gain

CHANNEL_WORDS = {'linear': 'linear velocity', 'angular': 'angular velocity', 'both': 'linear and angular velocity',
                 'gyro': 'gyro yaw rate'}


@dataclass(frozen=True)
class Candidate:
    """One effect to test: `name` on `channel`, parameter `param` searched in [low, high]."""

    name: str
    channel: str       # 'linear', 'angular', 'both' or 'gyro'
    param: str
    low: float
    high: float
    log_grid: bool = False   # search log-spaced (for parameters spanning decades)
    step: float | None = None  # search only multiples of this (delays: --dt)

    def grid(self, n: int = 40) -> np.ndarray:
        """Values to try before refining."""
        if self.step is not None:
            return self.step * np.arange(round(self.low / self.step), math.floor(self.high / self.step) + 1)
        if self.log_grid:
            return np.geomspace(self.low, self.high, n)
        return np.linspace(self.low, self.high, n)

    @property
    def touches(self) -> tuple[str, ...]:
        """Actuator channels (`linear`, `angular`) or `gyro` whose model this effect changes."""
        return ('linear', 'angular') if self.channel == 'both' else (self.channel,)

    def conflicts(self, other: Candidate) -> bool:
        """True if both set the same plant field (same effect on an overlapping channel)."""
        return self.name == other.name and bool(set(self.touches) & set(other.touches))


@dataclass(frozen=True)
class Effect:
    """A fitted effect: the candidate and its parameter value."""

    candidate: Candidate
    value: float

    @property
    def name(self) -> str:
        return self.candidate.name

    @property
    def channel(self) -> str:
        return self.candidate.channel

    @property
    def params(self) -> dict[str, float]:
        return {self.candidate.param: float(self.value)}

    @property
    def at_bound(self) -> str | None:
        """'low' or 'high' when the fit sits at that end of the search range (the truth may lie beyond)."""
        tolerance = 1e-3 * (self.candidate.high - self.candidate.low)
        if self.value <= self.candidate.low + tolerance:
            return 'low'
        return 'high' if self.value >= self.candidate.high - tolerance else None


MAX_DELAY_S = 0.5  # [s] the longest delay the library tries
MAX_SCALE = 2.0    # the largest velocity scale it tries


def candidate_library(*, max_command: dict[str, float], dt: float, reference_is_odometry: bool) -> list[Candidate]:
    """The candidates worth testing.

    Args:
        max_command: largest |input| per actuator channel ('linear', 'angular'), to scale thresholds.
        dt: actuator update period of the analysis [s]; delays are multiples of it.
        reference_is_odometry: the input is the odometry yaw rate and the gyro the only measurement, so
            only angular and gyro effects are identifiable (and angular `scale` stands for gyro scale too).
    """
    channels = ('angular',) if reference_is_odometry else ('linear', 'angular')
    both = () if reference_is_odometry else ('both',)
    out: list[Candidate] = []
    for ch in channels + both:
        out.append(Candidate('delay', ch, 'seconds', 0.0, MAX_DELAY_S, step=dt))
        out.append(Candidate('first_order_lag', ch, 'time_constant_s', 0.004, 1.0, log_grid=True))
    for ch in channels:
        c = max(max_command.get(ch, 0.0), 1e-6)
        out.append(Candidate('accel_limit', ch, 'max_accel', 0.02 * c, 200.0 * c, log_grid=True))
        out.append(Candidate('deadband', ch, 'threshold', 0.0, 0.5 * c))
        out.append(Candidate('saturation', ch, 'max', 0.2 * c, c))
        out.append(Candidate('scale', ch, 'factor', 0.1, MAX_SCALE))
    out.append(Candidate('gyro_bias', 'gyro', 'bias', -0.1, 0.1))
    if not reference_is_odometry:
        out.append(Candidate('gyro_scale', 'gyro', 'factor', 0.5, 1.5))
    return out


_FIELDS = {'delay': 'delay_s', 'first_order_lag': 'time_constant_s', 'accel_limit': 'accel_limit',
           'deadband': 'deadband', 'saturation': 'saturation', 'scale': 'scale'}


def _current(config: PlantConfig, effect: Effect) -> list[float | None]:
    """The value `config` gives the field `effect` sets, per channel it touches."""
    if effect.name.startswith('gyro'):
        return [getattr(config.sensors, effect.name)]
    return [getattr(getattr(config, ch), _FIELDS[effect.name]) for ch in effect.candidate.touches]


def config_changes(config: PlantConfig) -> dict:
    """The sections and fields of `config` that differ from the nominal model (`PlantConfig.ideal()`)."""
    ideal = PlantConfig.ideal().to_dict()
    out = {}
    for section, values in config.to_dict().items():
        if isinstance(values, dict):
            changed = {k: v for k, v in values.items() if v != ideal[section][k]}
            if changed:
                out[section] = changed
        elif values != ideal[section]:
            out[section] = values
    return out


def apply_effects(base: PlantConfig, effects: list[Effect]) -> PlantConfig:
    """A copy of `base` with each effect's field set to its fitted value (validated)."""
    config = copy.deepcopy(base)
    for effect in effects:
        if effect.name == 'gyro_bias':
            config.sensors.gyro_bias = float(effect.value)
        elif effect.name == 'gyro_scale':
            config.sensors.gyro_scale = float(effect.value)
        else:
            for ch in effect.candidate.touches:
                setattr(getattr(config, ch), _FIELDS[effect.name], float(effect.value))
    config.validate()
    return config


def _size(effect: Effect, v: float) -> str:
    """The value `v` of `effect`'s parameter in words, with its unit."""
    unit = 'm/s' if effect.channel == 'linear' else 'rad/s'
    if effect.name == 'delay':
        return f'{1e3 * v:.0f} ms'
    if effect.name == 'first_order_lag':
        return f'τ = {1e3 * v:.0f} ms'
    if effect.name == 'accel_limit':
        return f'{v:.3g} {unit}²'
    if effect.name in ('deadband', 'saturation'):
        return f'{v:.3g} {unit}'
    if effect.name == 'gyro_bias':
        return f'{v * 1e3:+.2f} mrad/s'
    return f'{v:.3f}'


_NOUNS = {'delay': 'pure delay between commanded and actual {what}',
          'first_order_lag': 'first-order lag between commanded and actual {what}',
          'accel_limit': 'acceleration limit on the {what}', 'deadband': 'deadband on the commanded {what}',
          'saturation': 'saturation of the {what}', 'scale': 'scale of the {what}', 'gyro_bias': 'gyro bias',
          'gyro_scale': 'gyro scale'}


def explain(effect: Effect, *, explained_fraction: float | None, T: float, base: PlantConfig | None = None) -> str:
    """One plain sentence: what the simulator leaves out (or, when `base` models it with another value,
    what that value should be), its size, and how much of the residual it explains."""
    what = CHANNEL_WORDS[effect.channel]
    v = effect.value
    ideal = _current(PlantConfig.ideal(), effect)[0]
    had = [] if base is None else _current(base, effect)
    if any(value != ideal for value in had):
        was = _size(effect, had[0]) if len(set(had)) == 1 else ' and '.join(
            f'{_size(effect, value)} ({ch})' for value, ch in zip(had, effect.candidate.touches))
        body = f"The simulator's {_NOUNS[effect.name].format(what=what)}, {was}, should be {_size(effect, v)}"
        if effect.name == 'first_order_lag':
            body += f' {_per_step(v, T)}'
    else:
        body = f'The simulator leaves out {_leaves_out(effect, T)}'
    bound = effect.at_bound
    if bound is not None:
        limit = effect.candidate.low if bound == 'low' else effect.candidate.high
        body += (f'; the fit sits at the {bound} end of its search range ({_size(effect, limit)}), so the true value '
                 'may lie beyond it or the effect is another one')
    tail = '' if explained_fraction is None else (
        f'; it explains {100 * explained_fraction:.0f} % of the held-out {CHANNEL_WORDS.get(_main_channel(effect), what)} '
        f'residual above the noise floor')
    return f'{body}{tail}.'


def _per_step(time_constant: float, T: float) -> str:
    """A lag's τ as the per-step gain of eq. (64)."""
    return f'(a = {lag_gain(time_constant, T):.2f} per {1e3 * T:.0f} ms step)'


def _leaves_out(effect: Effect, T: float) -> str:
    """What the simulator leaves out, with its size."""
    what = CHANNEL_WORDS[effect.channel]
    v = effect.value
    size = _size(effect, v)
    if effect.name == 'delay':
        return f'a pure delay between commanded and actual {what}: {size}'
    if effect.name == 'first_order_lag':
        return f'a first-order lag between commanded and actual {what}: {size} {_per_step(v, T)}'
    if effect.name == 'accel_limit':
        return f'an acceleration limit on the {what}: {size} (its ramp lengthens with the step size)'
    if effect.name == 'deadband':
        return f'a deadband on the commanded {what}: commands below {size} do not move the robot'
    if effect.name == 'saturation':
        return f'a saturation of the {what} at ±{size}'
    if effect.name == 'scale':
        return (f'a scale error on the {what}: the robot moves {size} × what it reports to move '
                f'({100 * (v - 1):+.1f} %)')
    if effect.name == 'gyro_bias':
        return f'a gyro bias of {size} ({math.degrees(v) * 3600:+.0f} °/h)'
    return f'a gyro scale error: the gyro reads {size} × the true yaw rate'


def _main_channel(effect: Effect) -> str:
    return 'gyro' if effect.name.startswith('gyro') else effect.channel
