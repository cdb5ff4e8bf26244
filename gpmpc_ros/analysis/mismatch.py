"""Sim-versus-real mismatch analysis: locate, name, fit and validate what a simulator leaves out.

The recorded inputs (commanded velocities, or the odometry yaw rate with `reference='odom-yaw-rate'`)
are replayed through the reference plant's actuator chain and sensor model
(`core.plant.actuator_response`, the same code the simulator runs) and compared with the measured
channels: `linear` (odometry v), `angular` (odometry w) and `gyro` (IMU yaw rate).

1. Locate: residual per channel (open-loop replay and one-step-ahead), noise floor from the
   measurements, windows and regimes whose residual exceeds the noise floor (chi-square, p-value).
2. Name: greedy forward selection over `effects.candidate_library`; each candidate's parameter is
   fitted on the part before `fit_fraction` of the input activity is over (`split_time`),
   candidates compete by BIC on one common sample, and one is kept only if it also lowers the
   held-out deviance. Delay, lag and slew limit compete on the same multi-size command steps,
   which is what tells them apart.
3. Check: Ljung-Box whiteness and input cross-correlation of what remains.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy import ndimage, optimize, stats as sps

from gpmpc_ros.analysis import stats
from gpmpc_ros.analysis.effects import (MAX_DELAY_S, MAX_SCALE, Candidate, Effect, apply_effects, candidate_library,
                                        config_changes, explain)
from gpmpc_ros.analysis.recording import Recording, Stream
from gpmpc_ros.core.checks import is_integer, is_real
from gpmpc_ros.core.plant import ActuatorConfig, PlantConfig, actuator_response

REFERENCES = ('commands', 'odom-yaw-rate')
REGIMES = ('bump', 'accelerating', 'stopped', 'creeping', 'turning', 'cruising')
STREAM_WIDTHS = {'cmd': 2, 'odom': 2, 'imu': 1}  # values per sample: [v, w], [v, w], [w]
#: A gyro whose correlation with every yaw-rate reference stays below this does not measure the yaw rate
#: (the Jackal's slipping skid-steer odometry still gives 0.53, a wrong IMU axis about 0).
MIN_GYRO_CORRELATION = 0.3
#: An IMU axis (or sign) correlating at least this well is suggested instead.
GOOD_GYRO_CORRELATION = 0.5
#: A gyro reading more than this many times the yaw rate it follows has the wrong units (deg/s reads 57.3 ×):
#: the library's scales stop at 2, and the Jackal's slipping odometry makes the gyro read 0.18 × its yaw rate.
MAX_GYRO_SLOPE = 5.0
DEG_PER_RAD = math.degrees(1.0)
#: A held-out deviance rise on one channel that chance gives once in 100 (χ² with 1 dof): a channel the
#: effect does not change (linear, held out at rest) rises about this much from the noise alone.
MAX_HELDOUT_RISE = float(sps.chi2.ppf(0.99, 1))
#: Actuator dynamics that trade against each other on one channel, so are also fitted in pairs (`_trials`).
PAIRED = ('delay', 'first_order_lag', 'accel_limit')
PAIR_PROFILE = 9       # values of the first member a pair's fit tries
PAIR_INNER_POINTS = 12  # grid of the second member at each
#: An effect that explains less than this share of the held-out residual above the noise floor is dropped.
MIN_EXPLAINED = 0.01


@dataclass
class AnalysisOptions:
    """Knobs of the analysis (defaults suit 20-50 Hz commands and odometry)."""

    reference: str = 'commands'   # 'commands' or 'odom-yaw-rate' (no commands: odometry w drives the gyro)
    dt: float = 0.01              # [s] actuator update period of the replay
    fit_fraction: float = 0.7     # share of the input activity fitted; the rest validates
    bic_threshold: float = 10.0   # an effect must lower BIC by this much ("very strong" evidence)
    max_effects: int = 4
    window_s: float = 2.0         # [s] length of the located windows (half-overlapping)
    alpha: float = 0.01           # family-wise significance of the located windows (Bonferroni)
    spike_sigma: float = 6.0      # a sample this many noise stds off its local median is a bump
    ljung_box_lags: int = 20

    def validate(self, options: dict[str, str] | None = None) -> None:
        """Raise ValueError naming the field and its allowed range.

        Args:
            options: field -> the command-line option that set it, named instead of the field.
        """
        options = options or {}

        def named(name: str) -> str:
            return f'{options[name]}:' if name in options else f'AnalysisOptions.{name}'
        if self.reference not in REFERENCES:
            raise ValueError(f'{named("reference")} must be one of {REFERENCES}, got {self.reference!r}')
        checks = {'dt': (self.dt, 1e-4, 0.1), 'fit_fraction': (self.fit_fraction, 0.2, 0.9),
                  'bic_threshold': (self.bic_threshold, 0.0, 1e6), 'max_effects': (self.max_effects, 0, 10),
                  'window_s': (self.window_s, 0.1, 60.0), 'alpha': (self.alpha, 1e-9, 0.5),
                  'spike_sigma': (self.spike_sigma, 3.0, 100.0), 'ljung_box_lags': (self.ljung_box_lags, 1, 200)}
        integers = ('max_effects', 'ljung_box_lags')  # counts: a sample lag or a number of effects
        for name, (value, low, high) in checks.items():
            is_kind = is_integer if name in integers else is_real
            if not (is_kind(value) and low <= value <= high):
                what = 'an integer' if name in integers else 'a number'
                raise ValueError(f'{named(name)} must be {what} in [{low}, {high}], got {value!r}')


@dataclass
class Channel:
    """One measured channel and the input that drives it."""

    name: str                  # 'linear', 'angular' or 'gyro'
    actuator: str              # actuator channel feeding it: 'linear' or 'angular'
    t: np.ndarray              # [s] measurement stamps
    measured: np.ndarray
    t_in: np.ndarray           # [s] input stamps
    u_in: np.ndarray           # input samples
    initial: float             # input in effect before the first sample
    noise: float = 0.0         # measurement-noise std from the data
    usable: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # not a bump sample
    fit: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))     # in the fitting part


@dataclass
class MismatchResult:
    """The report (JSON-ready) and the arrays the figures need."""

    report: dict
    channels: list[Channel]
    before: dict[str, np.ndarray]
    after: dict[str, np.ndarray]
    config_before: PlantConfig
    config_after: PlantConfig
    t_split: float


def finite_streams(recording: Recording) -> tuple[Recording, dict[str, int]]:
    """`recording` without the samples (stamp and values) of each stream that hold a NaN or inf, and
    how many each stream lost (streams that lost none are left out).

    Raises:
        ValueError: naming the recording and stream, for stamps that are not (n,), values not
            (n, STREAM_WIDTHS[stream]), or fewer than 2 finite samples.
    """
    kept: dict[str, Stream] = {}
    dropped: dict[str, int] = {}
    for name, width in STREAM_WIDTHS.items():
        stream = getattr(recording, name)
        if stream is None:
            continue
        t, values = np.asarray(stream.t, dtype=float), np.asarray(stream.values, dtype=float)
        if t.ndim != 1 or values.shape != (len(t), width):
            raise ValueError(f'{recording.source}: {name} stream must have stamps of shape (n,) and values of '
                             f'shape (n, {width}), got {t.shape} and {values.shape}')
        finite = np.isfinite(t) & np.all(np.isfinite(values), axis=1)
        if np.count_nonzero(finite) < 2:
            raise ValueError(f'{recording.source}: {name} stream has {np.count_nonzero(finite)} samples with finite '
                             f'stamp and values out of {len(t)}, need at least 2')
        kept[name] = Stream(t[finite], values[finite])
        if not finite.all():
            dropped[name] = int(np.count_nonzero(~finite))
    return dataclasses.replace(recording, **kept), dropped


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation, 0 when either is constant."""
    a, b = a - a.mean(), b - b.mean()
    denom = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / denom if denom > 0.0 else 0.0


def _turns(recording: Recording) -> bool:
    """True when odometry shows turning above its noise (the frame checks need it)."""
    w_odom = recording.odom.values[:, 1]
    return bool(np.std(w_odom) > 3.0 * stats.noise_floor(w_odom))


def check_odometry_sign(recording: Recording) -> None:
    """Raise ValueError when the odometry yaw rate turns against the commanded one (a negated angular.z).

    Fitted as effects, a negated odometry w gave "no candidate effect paid for itself" at 14 × its noise
    floor. Skipped without commands or when odometry shows no turning above its noise.
    """
    odom, cmd = recording.odom, recording.cmd
    if cmd is None or not _turns(recording):
        return
    sel = odom.t >= max(0.5, cmd.t[0])
    r_cmd = _correlation(odom.values[sel, 1], np.interp(odom.t[sel], cmd.t, cmd.values[:, 1]))
    if r_cmd > -GOOD_GYRO_CORRELATION:
        return
    imu = recording.imu
    in_imu = (imu.t >= odom.t[sel][0]) & (imu.t <= odom.t[-1])
    r_gyro = _correlation(imu.values[in_imu, 0], np.interp(imu.t[in_imu], odom.t, odom.values[:, 1]))
    if r_gyro >= GOOD_GYRO_CORRELATION:  # the gyro turns with the odometry: the commands are the odd one out
        fix = ('the odometry and the gyro both turn against the commands: the commanded angular.z has the wrong sign; '
               'check --cmd-topic and the sign its publisher uses')
    else:
        fix = ('the odometry publisher reports angular.z negated (REP 103: counter-clockwise is positive); '
               'fix its sign')
    raise ValueError(f'{recording.source}: the odometry yaw rate has the wrong sign: its correlation with the '
                     f'commanded yaw rate is {r_cmd:+.2f} and with the gyro {r_gyro:+.2f}; {fix}')


def check_gyro_axis(recording: Recording) -> None:
    """Raise ValueError when the gyro does not follow the yaw rate that odometry (and the commands) show,
    naming the IMU axis or sign that does, or follows it at a slope no gyro scale error gives (units).

    Fitted as actuator effects, a gyro read on the wrong axis gave four invented effects and a corrected
    simulator in which the robot does not turn; a gyro in deg/s "no candidate effect paid for itself".
    Skipped when odometry shows no turning above its noise.
    """
    odom, imu = recording.odom, recording.imu
    t_odom, w_odom = odom.t, odom.values[:, 1]
    if not _turns(recording):
        return
    sel = (imu.t >= max(0.5, t_odom[0])) & (imu.t <= t_odom[-1])
    references = {'odometry': np.interp(imu.t[sel], t_odom, w_odom)}
    if recording.cmd is not None:
        references['commanded'] = np.interp(imu.t[sel], recording.cmd.t, recording.cmd.values[:, 1])
    axis = recording.imu_axis
    flipped = axis[1:] if axis.startswith('-') else f'-{axis}'
    rates = {axis: imu.values[sel, 0], flipped: -imu.values[sel, 0]}
    if recording.gyro_axes is not None:
        for i, name in enumerate('xyz'):
            rates[name], rates[f'-{name}'] = recording.gyro_axes.values[sel, i], -recording.gyro_axes.values[sel, i]
    r = {a: {ref: _correlation(g, w) for ref, w in references.items()} for a, g in rates.items()}
    if max(r[axis].values()) >= MIN_GYRO_CORRELATION:
        ref = max(r[axis], key=r[axis].get)
        slope = float(np.polyfit(references[ref], rates[axis], 1)[0])
        if slope > MAX_GYRO_SLOPE:
            units = (f'a gyro in deg/s reads {DEG_PER_RAD:.1f} × one in rad/s' if abs(slope / DEG_PER_RAD - 1.0) < 0.2
                     else 'no gyro scale error is that large')
            raise ValueError(f'{recording.source}: the gyro (IMU axis {axis}) reads {slope:.1f} × the {ref} yaw rate '
                             f'(correlation {r[axis][ref]:+.2f}): {units}; sensor_msgs/Imu angular_velocity must be '
                             'in rad/s (REP 103): check the gyro units')
        return
    best = max(r, key=lambda a: r[a]['odometry'])
    seen = ', '.join(f'the {ref} yaw rate {value:+.2f}' for ref, value in r[axis].items())
    message = (f'{recording.source}: the gyro (IMU axis {axis}) does not measure the yaw rate: its correlation with '
               f'{seen}')
    if r[best]['odometry'] >= GOOD_GYRO_CORRELATION:
        w = references['odometry']
        slope = float(np.polyfit(w, rates[best], 1)[0])
        mounting = ('upside down' if best == flipped else
                    f'with its {best[-1]} axis {"down" if best.startswith("-") else "up"}')
        message += (f'; IMU axis {best} follows the odometry yaw rate (correlation {r[best]["odometry"]:+.2f}, slope '
                    f'{slope:.2f}): the IMU is mounted {mounting}, use --imu-axis {best}')
    else:
        message += (f'; no IMU axis follows it (best {best}, correlation {r[best]["odometry"]:+.2f}): check '
                    '--imu-topic and the gyro')
    raise ValueError(message)


def build_channels(recording: Recording, reference: str) -> list[Channel]:
    """Measured channels and their inputs for the chosen reference."""
    odom, imu = recording.odom, recording.imu
    if reference == 'odom-yaw-rate':
        # Odometry reports the mean rate over the interval ending at its stamp: centre it on the interval.
        half = 0.5 * float(np.median(np.diff(odom.t)))
        return [Channel('gyro', 'angular', imu.t, imu.values[:, 0], odom.t - half, odom.values[:, 1],
                        initial=float(odom.values[0, 1]))]
    if recording.cmd is None:
        raise ValueError(f'{recording.source}: no commanded velocities; use --reference odom-yaw-rate')
    cmd = recording.cmd
    return [Channel('linear', 'linear', odom.t, odom.values[:, 0], cmd.t, cmd.values[:, 0], initial=0.0),
            Channel('angular', 'angular', odom.t, odom.values[:, 1], cmd.t, cmd.values[:, 1], initial=0.0),
            Channel('gyro', 'angular', imu.t, imu.values[:, 0], cmd.t, cmd.values[:, 1], initial=0.0)]


class Replay:
    """Predictions of each channel under a PlantConfig, cached per actuator configuration."""

    def __init__(self, channels: list[Channel], dt: float) -> None:
        self.channels = {c.name: c for c in channels}
        self.dt = dt
        self._cache: dict[tuple, np.ndarray] = {}

    def actual(self, channel: Channel, actuator: ActuatorConfig) -> np.ndarray:
        """Actual velocity of `channel`'s actuator at its stamps."""
        key = (channel.name, tuple(vars(actuator).items()))
        if key not in self._cache:
            if len(self._cache) > 2000:
                self._cache.clear()
            self._cache[key] = actuator_response(channel.t_in, channel.u_in, channel.t, actuator, dt=self.dt,
                                                 initial=channel.initial)
        return self._cache[key]

    def predict(self, config: PlantConfig, name: str) -> np.ndarray:
        """What the simulator `config` says channel `name` measures (noise-free)."""
        channel = self.channels[name]
        actual = self.actual(channel, getattr(config, channel.actuator))
        if name == 'gyro':
            return config.sensors.gyro_scale * actual + config.sensors.gyro_bias
        return actual


def _spikiness(values: np.ndarray) -> np.ndarray:
    """How far each sample stands off its 7-sample median (a step edge does not, a one-sample kick does)."""
    return np.abs(values - ndimage.median_filter(values, size=7, mode='nearest'))


def detect_bumps(channel: Channel, *, spike_sigma: float) -> np.ndarray:
    """Indices of isolated spikes the input does not explain: samples more than `spike_sigma` noise
    stds further off their 7-sample median than the input, scaled by the library's largest scale,
    stands off its own anywhere from its longest delay before to one input period after the sample.

    An MPC's command chatters from frame to frame, and the actuator passes that on: measured alone,
    the lagged response to it gave 262 angular bump times (odometry's w and the gyro) in a 30 s loop
    bag of 909 frames, and masking them hid the lag. A terrain bump is a spike with no kick in the input.
    """
    measured = _spikiness(channel.measured)
    candidates = np.flatnonzero(measured > spike_sigma * channel.noise)
    if candidates.size == 0 or channel.u_in.size < 2:
        return candidates
    driving = _spikiness(channel.u_in)
    period = float(np.median(np.diff(channel.t_in)))
    lo = np.searchsorted(channel.t_in, channel.t[candidates] - MAX_DELAY_S - period, side='left')
    hi = np.searchsorted(channel.t_in, channel.t[candidates] + period, side='right')
    explained = MAX_SCALE * np.array([driving[a:b].max() if b > a else 0.0 for a, b in zip(lo, hi)])
    return candidates[measured[candidates] - explained > spike_sigma * channel.noise]


def _merged(times: list[float], *, gap: float) -> list[float]:
    """`times` sorted, each run of times less than `gap` [s] apart kept as its first."""
    merged: list[float] = []
    for t in sorted(times):
        if not merged or t - merged[-1] >= gap:
            merged.append(t)
    return merged


def _regimes(channel: Channel, t_in_all: dict[str, tuple[np.ndarray, np.ndarray]], bump: np.ndarray) -> np.ndarray:
    """Regime label of each sample of `channel`, from the inputs at its stamps."""
    labels = np.full(len(channel.t), 'cruising', dtype=object)
    own_t, own_u = t_in_all[channel.actuator]
    u = np.interp(channel.t, own_t, own_u)
    scale = max(float(np.max(np.abs(own_u))), 1e-9)
    recent = np.interp(channel.t - 0.5, own_t, own_u)  # [s] half a second ago
    other = t_in_all.get('angular' if channel.actuator == 'linear' else 'linear')
    if other is not None:
        w = np.interp(channel.t, *other)
        labels[np.abs(w) > 0.3 * max(float(np.max(np.abs(other[1]))), 1e-9)] = 'turning'
    labels[(np.abs(u) > 1e-9) & (np.abs(u) < 0.15 * scale)] = 'creeping'
    labels[np.abs(u) <= 1e-9] = 'stopped'
    labels[np.abs(u - recent) > 0.2 * scale] = 'accelerating'
    labels[bump] = 'bump'
    return labels


class Selector:
    """Fits candidates and compares models by BIC on the fitting part and deviance on the held-out part."""

    def __init__(self, replay: Replay, base: PlantConfig) -> None:
        self.replay = replay
        self.base = base
        self.evaluations = 0

    def residual(self, config: PlantConfig, name: str, part: str) -> np.ndarray:
        """Measured − predicted on the usable samples of 'fit' or 'held' part."""
        channel = self.replay.channels[name]
        sel = channel.usable & (channel.fit if part == 'fit' else ~channel.fit)
        return channel.measured[sel] - self.replay.predict(config, name)[sel]

    def channels_of(self, candidate: Candidate) -> list[str]:
        """Measured channels a candidate changes."""
        touched = candidate.touches
        return [c.name for c in self.replay.channels.values()
                if (c.name == 'gyro' and 'gyro' in touched) or c.actuator in touched]

    def objective(self, config: PlantConfig, names: list[str]) -> float:
        """−2 log-likelihood (σ profiled out) of the fitting part."""
        self.evaluations += 1
        total = 0.0
        for name in names:
            r = self.residual(config, name, 'fit')
            total += len(r) * math.log(max(float(r @ r) / len(r), 1e-300))
        return total

    def fit(self, effects: list[Effect], index: int, *, points: int = 40) -> Effect:
        """Refit effect `index` of `effects` with the others held: grid (`points` values unless the candidate
        has a step), then bounded Brent."""
        candidate = effects[index].candidate
        names = self.channels_of(candidate)

        def cost(value: float) -> float:
            trial = effects[:index] + [Effect(candidate, value)] + effects[index + 1:]
            return self.objective(apply_effects(self.base, trial), names)

        grid = candidate.grid(points)
        costs = np.array([cost(v) for v in grid])
        best = int(np.argmin(costs))
        if candidate.step is not None or len(grid) < 3:
            return Effect(candidate, float(grid[best]))
        lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
        to_x: Callable[[float], float] = math.log if candidate.log_grid else float
        from_x: Callable[[float], float] = math.exp if candidate.log_grid else float
        res = optimize.minimize_scalar(lambda x: cost(from_x(x)), bounds=(to_x(lo), to_x(hi)), method='bounded',
                                       options={'xatol': 1e-4})
        value = from_x(res.x) if res.fun < costs[best] else float(grid[best])
        return Effect(candidate, float(np.clip(value, candidate.low, candidate.high)))

    def fit_pair(self, effects: list[Effect], first: Candidate, second: Candidate) -> list[Effect]:
        """`effects` and the two candidates fitted jointly: `first` profiled over PAIR_PROFILE values of its grid,
        then over every grid value between the best one's neighbours, with `second` fitted at each; then both
        refined in turn from the best.

        Refitted one at a time, a delay plus a lag stayed where the lag alone had put them (a lag of 124 ms
        for 50 ms + 80 ms, then an invented acceleration limit): the two trade along a narrow ridge.
        """
        grid = first.grid()
        names = self.channels_of(first)
        profile: dict[int, tuple[float, list[Effect]]] = {}

        def profiled(indices: np.ndarray) -> int:
            for index in indices:
                if index not in profile:
                    trial = effects + [Effect(first, float(grid[index])), Effect(second, second.low)]
                    trial[-1] = self.fit(trial, len(trial) - 1, points=PAIR_INNER_POINTS)
                    profile[index] = (self.objective(apply_effects(self.base, trial), names), trial)
            return min(profile, key=lambda i: profile[i][0])

        coarse = np.unique(np.linspace(0, len(grid) - 1, PAIR_PROFILE).round().astype(int))
        best = int(np.searchsorted(coarse, profiled(coarse)))
        trial = profile[profiled(np.arange(coarse[max(best - 1, 0)], coarse[min(best + 1, len(coarse) - 1)] + 1))][1]
        for _ in range(2):
            for i in (len(trial) - 2, len(trial) - 1):
                trial[i] = self.fit(trial, i)
        return trial

    def compare(self, current: list[Effect], proposed: list[Effect], names: list[str]) -> dict[str, float]:
        """Deviance drop on the fitting part (weighted for residual autocorrelation), ΔBIC, p, held-out drop
        (in total and on the channel it drops least)."""
        cur, new = apply_effects(self.base, current), apply_effects(self.base, proposed)
        k = len(proposed) - len(current)
        drop, n_eff, held_drops = 0.0, 0.0, []
        for name in names:
            r_cur, r_new = self.residual(cur, name, 'fit'), self.residual(new, name, 'fit')
            weight = stats.white_weight(r_new)
            drop += weight * len(r_new) * (math.log(max(r_cur @ r_cur, 1e-300)) - math.log(max(r_new @ r_new, 1e-300)))
            n_eff += weight * len(r_new)
            h_cur, h_new = self.residual(cur, name, 'held'), self.residual(new, name, 'held')
            if len(h_new):
                held_drops.append(weight * len(h_new) * (math.log(max(h_cur @ h_cur, 1e-300))
                                                         - math.log(max(h_new @ h_new, 1e-300))))
        return {'delta_bic': drop - k * math.log(max(n_eff, 2.0)),
                'p_value': float(sps.chi2.sf(max(drop, 0.0), max(k, 1))), 'heldout_deviance_drop': sum(held_drops),
                'heldout_worst_channel_drop': min(held_drops, default=0.0)}

    def explained(self, effects: list[Effect], effect: Effect) -> tuple[float, float | None]:
        """What removing `effect` from the model `effects` adds to the held-out mean square residual of its
        channels, and that as a share of their residual above the noise floor (None when that is nil)."""
        with_it = apply_effects(self.base, effects)
        without = apply_effects(self.base, [e for e in effects if e is not effect])
        gained, excess = 0.0, 0.0
        for name in self.channels_of(effect.candidate):
            r_without, r_with = self.residual(without, name, 'held'), self.residual(with_it, name, 'held')
            noise = self.replay.channels[name].noise
            gained += float(np.mean(r_without ** 2) - np.mean(r_with ** 2))
            excess += max(float(np.mean(r_without ** 2)) - noise ** 2, 1e-300)
        return gained, (float(np.clip(gained / excess, 0.0, 1.0)) if excess > 1e-299 else None)


def _acceptable(score: dict[str, float], options: AnalysisOptions) -> bool:
    """True for a candidate that pays by BIC, lowers the held-out deviance, and makes no channel it touches fit
    the held-out part worse beyond chance: a gyro read on the wrong axis was "corrected" by effects that
    fitted it and made odometry's w 2.3 times worse."""
    return (score['delta_bic'] >= options.bic_threshold and score['heldout_deviance_drop'] > 0.0
            and score['heldout_worst_channel_drop'] >= -MAX_HELDOUT_RISE)


def _trials(selector: Selector, effects: list[Effect], library: list[Candidate],
            threshold: float) -> list[tuple[float, list[Effect], list[dict]]]:
    """Each candidate, and each pair of actuator dynamics on the channel of the best single one when that lowers
    BIC by `threshold`, added to `effects` and fitted: (ΔBIC of the addition, the added effects, each one's
    score given the rest), best first.

    A pair's members are each scored on what they add to the model holding the other, so each must pay by
    itself: a delay with a lag, fitted one at a time, gave an invented acceleration limit instead.
    """
    trials = []
    for candidate in library:
        if any(candidate.conflicts(e.candidate) for e in effects):
            continue
        fitted = selector.fit(effects + [Effect(candidate, candidate.low)], len(effects))
        score = selector.compare(effects, effects + [fitted], selector.channels_of(candidate))
        trials.append((score['delta_bic'], [fitted], [score]))
    single = [(delta_bic, added[0].channel) for delta_bic, added, _ in trials if added[0].name in PAIRED]
    best_bic, channel = max(single, default=(-math.inf, None))
    dynamics = [c for c in library if best_bic >= threshold and c.name in PAIRED and c.channel == channel
                and not any(c.conflicts(e.candidate) for e in effects)]
    for i, first in enumerate(dynamics):
        for second in dynamics[i + 1:]:
            names = selector.channels_of(first)
            pair = selector.fit_pair(effects, first, second)
            total = selector.compare(effects, pair, names)
            members = [selector.compare([e for e in pair if e is not member], pair, names) for member in pair[-2:]]
            trials.append((total['delta_bic'], pair[-2:], members))
    return sorted(trials, key=lambda trial: -trial[0])


def _select(selector: Selector, library: list[Candidate], options: AnalysisOptions,
            progress: Callable[[str], None]) -> tuple[list[Effect], dict[int, dict]]:
    """Greedy forward selection; returns the effects and each one's evidence at the time it was added."""
    effects: list[Effect] = []
    evidence: dict[int, dict] = {}
    while len(effects) < options.max_effects:
        trials = [t for t in _trials(selector, effects, library, options.bic_threshold)
                  if len(effects) + len(t[1]) <= options.max_effects]
        # The best candidate that passes, not the best one: a gyro reading 0.4 x the yaw rate was best fitted
        # by an angular scale that ruined odometry's w, and its gyro_scale (second) was never tried.
        passing = [t for t in trials if all(_acceptable(score, options) for score in t[2])]
        if not passing:
            break
        delta_bic, added, scores = passing[0]
        touched = set(selector.channels_of(added[0].candidate))
        rivals = [t for t in passing[1:] if set(selector.channels_of(t[1][0].candidate)) & touched]
        runner_up = ({'name': ' + '.join(e.name for e in rivals[0][1]), 'channel': rivals[0][1][0].channel,
                      'delta_bic_behind': float(delta_bic - rivals[0][0])} if rivals else None)
        for effect, score in zip(added, scores):
            effects.append(effect)
            evidence[id(effect.candidate)] = {**score, 'runner_up': runner_up}
        for _ in range(2):  # joint refit: coordinate descent over everything selected
            for i in range(len(effects)):
                effects[i] = selector.fit(effects, i)
        progress(f'selected {" + ".join(e.name for e in added)} ({added[0].channel}) ΔBIC={delta_bic:.1f}')
    return _prune(selector, effects, progress), evidence


def _prune(selector: Selector, effects: list[Effect], progress: Callable[[str], None]) -> list[Effect]:
    """`effects` without those the final model does not need on the held-out part (removing one does not
    raise its residual, or by less than MIN_EXPLAINED of the excess over the noise floor), the weakest
    dropped first and the rest refitted each time.

    The greedy steps each lowered the held-out deviance, but the joint refit can make a later effect
    take over an earlier one's part: one named at "explains 0 %" is not supported by the data.
    """
    effects = list(effects)
    while effects:
        weak = []
        for i, effect in enumerate(effects):
            gained, share = selector.explained(effects, effect)
            if gained <= 0.0 or (share is not None and share < MIN_EXPLAINED):
                weak.append((gained, i))
        if not weak:
            break
        dropped = effects.pop(min(weak)[1])
        progress(f'dropped {dropped.name} ({dropped.channel}): the held-out part does not need it in the final model')
        for i in range(len(effects)):
            effects[i] = selector.fit(effects, i)
    return effects


def _locate(channel: Channel, residual: np.ndarray, regimes: np.ndarray, options: AnalysisOptions) -> list[dict]:
    """Merged half-overlapping windows whose standardised residual is significant (Bonferroni)."""
    z = residual / channel.noise
    t = channel.t
    starts = np.arange(t[0], max(t[-1] - options.window_s, t[0]) + 1e-9, options.window_s / 2.0)
    flagged = []
    for start in starts:
        sel = (t >= start) & (t < start + options.window_s) & channel.usable
        if sel.sum() >= 5 and stats.chi_square_test(z[sel])[1] < options.alpha / len(starts):
            flagged.append([start, start + options.window_s])
    merged: list[list[float]] = []
    for start, end in flagged:
        if merged and start <= merged[-1][1]:
            merged[-1][1] = end
        else:
            merged.append([start, end])
    out = []
    for start, end in merged:
        sel = (t >= start) & (t < end) & channel.usable
        stat, p = stats.chi_square_test(z[sel])
        share = {r: float(np.sum(z[sel & (regimes == r)] ** 2)) for r in REGIMES}
        out.append({'channel': channel.name, 't_start': float(start), 't_end': float(min(end, t[-1])),
                    'regime': max(share, key=share.get), 'statistic': stat, 'p_value': p})
    return out


def _regime_table(channel: Channel, residual: np.ndarray, regimes: np.ndarray) -> dict:
    z = residual / channel.noise
    out = {}
    for regime in REGIMES:
        sel = regimes == regime
        if regime != 'bump':
            sel &= channel.usable
        if sel.any():
            stat, p = stats.chi_square_test(z[sel])
            out[regime] = {'fraction': float(sel.mean()), 'rms_over_noise': float(np.sqrt(np.mean(z[sel] ** 2))),
                           'statistic': stat, 'p_value': p}
    return out


def _one_step(channel: Channel, config: PlantConfig, predicted: np.ndarray, dt: float) -> np.ndarray:
    """One-step-ahead prediction: the open-loop replay corrected by the last measured deviation,
    which the actuator's lag carries over by (1 − a)^(h/dt) across a sample gap h."""
    tau = getattr(config, channel.actuator).time_constant_s
    h = np.diff(channel.t)
    carry = np.zeros_like(h) if tau == 0.0 else np.exp(-h / tau)
    out = predicted.copy()
    out[1:] += carry * (channel.measured[:-1] - predicted[:-1])
    return out


def timing_lead(channel: Channel, predicted: np.ndarray, *, bic_threshold: float) -> dict[str, float | None]:
    """How far `channel`'s measurement leads the model's `predicted` response to its input: the shift (a
    multiple of the sample period, up to MAX_DELAY_S) of the prediction that best fits the usable samples,
    its residual RMSE against that at no shift, and the BIC drop it brings (one parameter, weighted for the
    residual's autocorrelation). `lead_s` is None unless the drop reaches `bic_threshold` and the shift is
    longer than the input's period: a held input is only timed to within one (an effect-free 50 Hz odometry
    input led its 100 Hz gyro by 10 ms, ΔBIC 13).

    Delays are ≥ 0, so no candidate expresses a measurement ahead of its input: the Husky's gyro leads its
    odometry by about 0.4 s (correlation 0.86 → 0.95 shifted), and that read as "located, not named".
    """
    period = float(np.median(np.diff(channel.t)))
    shifts = period * np.arange(0, int(MAX_DELAY_S / period) + 1)
    sel = channel.usable & (channel.t + shifts[-1] <= channel.t[-1])  # one sample for every shift
    rss = np.array([float(np.sum((channel.measured - np.interp(channel.t + shift, channel.t, predicted))[sel] ** 2))
                    for shift in shifts])
    best = int(np.argmin(rss))
    n = int(np.count_nonzero(sel))
    shifted = (channel.measured - np.interp(channel.t + shifts[best], channel.t, predicted))[sel]
    n_eff = stats.white_weight(shifted) * n
    delta_bic = (n_eff * math.log(max(rss[0], 1e-300) / max(rss[best], 1e-300)) - math.log(max(n_eff, 2.0))
                 if best else 0.0)
    resolved = shifts[best] > float(np.median(np.diff(channel.t_in)))
    return {'lead_s': float(shifts[best]) if delta_bic >= bic_threshold and resolved else None,
            'rmse_no_shift': math.sqrt(rss[0] / max(n, 1)), 'rmse_best_shift': math.sqrt(rss[best] / max(n, 1)),
            'best_shift_s': float(shifts[best]), 'delta_bic': float(delta_bic)}


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float('nan')


def split_time(inputs: dict[str, tuple[np.ndarray, np.ndarray]], *, fraction: float, duration: float) -> float:
    """[s] When `fraction` of the inputs' activity is over: each input's total variation, the
    actuators weighted alike; `fraction` of `duration` when no input varies.

    A servo recording ends at rest: split by time, a 30 s loop bag that reached its target at 13 s held
    out 9 s of zero commands, where no effect can lower the deviance, and the lag it showed
    (τ = 72 ms, 40× the noise floor) went unnamed.
    """
    times, weights = [], []
    for t_in, u_in in inputs.values():
        change = np.abs(np.diff(u_in))
        if change.sum() > 0.0:
            times.append(t_in[1:])
            weights.append(change / change.sum())
    if not times:
        return fraction * duration
    order = np.argsort(np.concatenate(times), kind='stable')
    t, activity = np.concatenate(times)[order], np.cumsum(np.concatenate(weights)[order]) / len(times)
    return float(t[np.searchsorted(activity, fraction)])


def _check_length(recording: Recording, channel: Channel, t_split: float, options: AnalysisOptions) -> None:
    """A ValueError naming the recording when `channel` has too few usable samples on either side of the
    split: the whiteness tests correlate over ±`ljung_box_lags` samples of each part."""
    need = 2 * options.ljung_box_lags + 1
    fit = int(np.count_nonzero(channel.usable & channel.fit))
    held = int(np.count_nonzero(channel.usable & ~channel.fit))
    if min(fit, held) < need:
        raise ValueError(f'{recording.source}: too short to analyse: {channel.name} has {fit} usable samples before '
                         f'the split at {t_split:.2f} s and {held} after it (the first 0.5 s is not used), need '
                         f'{need} in each; record longer or change --fit-fraction')


def _prepare_channels(recording: Recording, channels: list, inputs: dict, t_split: float,
                      options: AnalysisOptions) -> tuple[dict, dict[str, tuple[list[float], list[float], list[float]]]]:
    """Mark each channel's usable and fitting samples, its noise floor and bumps (left out of the fit); return
    each channel's regimes and, per axis, the bumps seen (times, sample periods, p-values)."""
    bumps_seen: dict[str, tuple[list[float], list[float], list[float]]] = {}
    regimes = {}
    for c in channels:
        c.usable = c.t >= 0.5  # the first half second: the robot's state before recording is unknown
        c.fit = c.t < t_split
        _check_length(recording, c, t_split, options)  # before the noise floor, which needs samples too
        c.noise = stats.noise_floor(c.measured)
        spikes = detect_bumps(c, spike_sigma=options.spike_sigma)
        bump = np.zeros(len(c.t), bool)
        for offset in (-1, 0, 1):
            bump[np.clip(spikes + offset, 0, len(c.t) - 1)] = True
        c.usable &= ~bump
        _check_length(recording, c, t_split, options)
        regimes[c.name] = _regimes(c, inputs, bump)
        if spikes.size:
            p0 = 2.0 * sps.norm.sf(options.spike_sigma)
            seen = bumps_seen.setdefault('linear' if c.name == 'linear' else 'angular', ([], [], []))
            seen[0].extend(c.t[spikes].tolist())
            seen[1].append(float(np.median(np.diff(c.t))))
            seen[2].append(float(sps.binom.sf(spikes.size - 1, len(c.t), p0)))
    return regimes, bumps_seen


def _compare(channels: list, before: dict, after: dict, regimes: dict, *, base: PlantConfig, corrected: PlantConfig,
             effects: list, selector: Selector, options: AnalysisOptions) -> dict[str, Any]:
    """Per channel, the simulator `base` against the `corrected` one: the located windows and regime table of
    the residual before, the fit (RMSE before/after on the fitted and held-out parts), open-loop and one-step
    residual RMSE, and the diagnostics of the remaining residual (whiteness, input cross-correlation, timing)."""
    located, regime_tables, fit, residual_rmse, diagnostics = [], {}, {}, {}, {}
    for c in channels:
        r_before, r_after = c.measured - before[c.name], c.measured - after[c.name]
        located += _locate(c, r_before, regimes[c.name], options)
        regime_tables[c.name] = _regime_table(c, r_before, regimes[c.name])
        fit_sel, held_sel = c.usable & c.fit, c.usable & ~c.fit
        fit[c.name] = {'rmse_before': _rmse(r_before[fit_sel]), 'rmse_after': _rmse(r_after[fit_sel]),
                       'heldout_rmse_before': _rmse(r_before[held_sel]), 'heldout_rmse_after': _rmse(r_after[held_sel]),
                       'noise_floor': c.noise}
        residual_rmse[c.name] = {
            'open_loop_before': _rmse(r_before[c.usable]), 'open_loop_after': _rmse(r_after[c.usable]),
            'one_step_before': _rmse((c.measured - _one_step(c, base, before[c.name], options.dt))[c.usable]),
            'one_step_after': _rmse((c.measured - _one_step(c, corrected, after[c.name], options.dt))[c.usable])}
        k = sum(1 for e in effects if c.name in selector.channels_of(e.candidate))
        remaining = r_after[c.usable]
        driving = np.interp(c.t, c.t_in, c.u_in)[c.usable]
        diagnostics[c.name] = {
            'ljung_box': stats.ljung_box(remaining, lags=options.ljung_box_lags, fitted_params=k),
            'cross_correlation_input': stats.cross_correlation(remaining, driving, max_lag=options.ljung_box_lags),
            'cross_correlation_input_rate': stats.cross_correlation(remaining, np.gradient(driving),
                                                                    max_lag=options.ljung_box_lags),
            'timing_lead': timing_lead(c, after[c.name], bic_threshold=options.bic_threshold)}
    return {'located': located, 'regimes': regime_tables, 'fit': fit, 'residual_rmse': residual_rmse,
            'diagnostics': diagnostics}


def _effect_reports(effects: list, evidence: dict, selector: Selector, base: PlantConfig) -> list[dict[str, Any]]:
    """Each selected effect: its parameters, one-sentence explanation and evidence."""
    reports = []
    for effect in effects:
        _, fraction = selector.explained(effects, effect)
        score = evidence[id(effect.candidate)]
        reports.append({
            'name': effect.name, 'channel': effect.channel, 'params': effect.params,
            'explanation': explain(effect, explained_fraction=fraction, T=base.T, base=base),
            'evidence': {'delta_bic': float(score['delta_bic']), 'p_value': float(score['p_value']),
                         'heldout_deviance_drop': float(score['heldout_deviance_drop']),
                         'heldout_explained_fraction': fraction, 'runner_up': score.get('runner_up'),
                         'at_search_bound': effect.at_bound}})
    return reports


def _bump_reports(bumps_seen: dict[str, tuple[list[float], list[float], list[float]]]) -> list[dict[str, Any]]:
    """The bumps of each axis as a reported (not modelled) effect."""
    reports = []
    for channel, (seen, periods, p_values) in bumps_seen.items():
        times = _merged(seen, gap=max(periods))  # odometry's w and the gyro see one bump on one axis
        reports.append({
            'name': 'bumps', 'channel': channel, 'params': {'times': [round(t, 3) for t in times]},
            'explanation': (f'The recording has {len(times)} impulsive {channel}-velocity disturbances '
                            f'(terrain bumps) that the simulator does not produce; they are reported and '
                            f'left out of the fit, not modelled.'),
            'evidence': {'delta_bic': None, 'p_value': float(min(p_values))}})
    return reports


def analyse(recording: Recording, *, base: PlantConfig | None = None, base_source: str | None = None,
            options: AnalysisOptions | None = None,
            progress: Callable[[str], None] = lambda message: None) -> MismatchResult:
    """Locate, name, fit and validate the mismatch between `recording` and the simulator `base`.

    Args:
        recording: the measured streams; samples holding a NaN or inf are left out (the report's
            `dropped_samples` counts them per stream).
        base: reference simulator; default the nominal model (ideal actuators and sensors).
        base_source: where `base` came from (a `--sim` file), for the report.
        options: analysis knobs.
        progress: called with one-line progress messages.

    Raises:
        ValueError: naming the recording, for malformed or too short streams, a gyro that does not
            measure the yaw rate or reads it in other units (`check_gyro_axis`), an odometry yaw rate of the
            wrong sign (`check_odometry_sign`).
    """
    options = options or AnalysisOptions()
    options.validate()
    base = base or PlantConfig.ideal()
    for warning in recording.warnings:
        progress(f'warning: {warning}')
    recording, dropped = finite_streams(recording)
    for name, n in dropped.items():
        progress(f'{name}: dropped {n} of {len(getattr(recording, name)) + n} samples with a non-finite stamp '
                 'or value')
    channels = build_channels(recording, options.reference)
    inputs = {c.actuator: (c.t_in, c.u_in) for c in channels}
    t_split = split_time(inputs, fraction=options.fit_fraction, duration=recording.duration)
    progress(f'split at {t_split:.2f} s of {recording.duration:.2f} s: {100 * options.fit_fraction:.0f} % of the '
             'input activity is fitted, the rest validates')
    regimes, bumps_seen = _prepare_channels(recording, channels, inputs, t_split, options)
    progress(f'{len(channels)} channel(s); noise floor ' + ', '.join(f'{c.name} {c.noise:.2g}' for c in channels))
    check_odometry_sign(recording)
    check_gyro_axis(recording)

    replay = Replay(channels, options.dt)
    selector = Selector(replay, base)
    max_command = {c.actuator: float(np.max(np.abs(c.u_in))) for c in channels}
    library = candidate_library(max_command=max_command, dt=options.dt,
                                reference_is_odometry=options.reference == 'odom-yaw-rate')
    effects, evidence = _select(selector, library, options, progress)
    corrected = apply_effects(base, effects)
    progress(f'{selector.evaluations} model evaluations')

    before = {c.name: replay.predict(base, c.name) for c in channels}
    after = {c.name: replay.predict(corrected, c.name) for c in channels}
    comparison = _compare(channels, before, after, regimes, base=base, corrected=corrected, effects=effects,
                          selector=selector, options=options)
    report = {'mismatch_found': bool(effects) or bool(comparison['located']),
              'reference': options.reference, 'source': recording.source, 'duration_s': recording.duration,
              'topics': {**recording.topics, 'imu_axis': recording.imu_axis}, 'warnings': list(recording.warnings),
              'sim': base_source, 'sim_changes': config_changes(base),
              'split_time_s': t_split, 'dropped_samples': dropped,
              'located': comparison['located'],
              'effects': _effect_reports(effects, evidence, selector, base) + _bump_reports(bumps_seen),
              'fit': comparison['fit'], 'corrected_sim': None, 'residual_rmse': comparison['residual_rmse'],
              'regimes': comparison['regimes'], 'diagnostics': comparison['diagnostics'],
              'corrected_config': corrected.to_dict()}
    return MismatchResult(report, channels, before, after, base, corrected, t_split)
