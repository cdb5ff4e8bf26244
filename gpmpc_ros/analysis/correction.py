"""Turning fitted effects into a correction of the controller's nominal model (eq. 11).

The nominal model assumes v_k = v_d. Of the fitted effects, the linear ones fit the 5-state model
o = [x, y, θ, v_{k-1}, w_{k-1}] directly: a first-order lag (eq. 64 with a fitted gain), a
velocity scale, and the gyro bias and scale in the heading. A delay of d steps needs the last d
inputs in the state; deadband, saturation and slew limits are non-smooth and are left to the GP
(or to input constraints). `NominalCorrection.needs` lists what a controller must add for those.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gpmpc_ros.core.nominal import nominal_step
from gpmpc_ros.core.plant import PlantConfig, lag_gain


@dataclass(frozen=True)
class NominalCorrection:
    """Per-channel (v, w) lag gain a per control period, motion scale, and the gyro's bias and scale."""

    lag_gain: tuple[float, float] = (1.0, 1.0)   # a in v_k = v_{k-1} + a (v_d − v_{k-1}); 1 = nominal
    scale: tuple[float, float] = (1.0, 1.0)      # actual motion / commanded after the lag
    gyro_bias: float = 0.0                       # [rad/s] added to the heading rate
    gyro_scale: float = 1.0
    needs: list[str] = field(default_factory=list)  # effects this 5-state correction cannot carry


def nominal_correction(config: PlantConfig, *, T: float) -> NominalCorrection:
    """The correction that makes `nominal_step` follow the plant `config` at control period T [s]."""
    if not T > 0.0:
        raise ValueError(f'T must be > 0, got {T}')
    gains, needs = [], []
    for name in ('linear', 'angular'):
        ch = getattr(config, name)
        gains.append(lag_gain(ch.time_constant_s, T))
        if ch.delay_s > 0.0:
            needs.append(f'{name} delay {ch.delay_s:.3f} s: augment the state with the last '
                         f'{math.ceil(ch.delay_s / T - 1e-9)} inputs (or predict the measurement forward)')
        for effect, value in (('deadband', ch.deadband), ('saturation', ch.saturation),
                              ('accel_limit', ch.accel_limit)):
            if value:
                needs.append(f'{name} {effect} {value:g}: non-smooth, leave it to the GP or the input bounds')
    if config.sensors.camera_latency_s > 0.0:
        needs.append(f'camera latency {config.sensors.camera_latency_s:.3f} s: predict the feature forward')
    return NominalCorrection(lag_gain=(gains[0], gains[1]), scale=(config.linear.scale, config.angular.scale),
                             gyro_bias=config.sensors.gyro_bias, gyro_scale=config.sensors.gyro_scale, needs=needs)


def corrected_step(o: np.ndarray, u: np.ndarray, correction: NominalCorrection, *, T: float, y_c: float) -> np.ndarray:
    """m(o, u) of eq. (11) with the actual velocities the correction predicts instead of u.

    o[3:5] are the measured actual velocities of the last interval; the lag acts before the scale
    (the plant's order), so the lag state is o[3:5] / scale.
    """
    a = np.asarray(correction.lag_gain)
    scale = np.asarray(correction.scale)
    lagged = np.asarray(o[3:5], dtype=float) / scale
    actual = scale * (lagged + a * (np.asarray(u, dtype=float) - lagged))  # eq. (64) with the fitted a
    out = nominal_step(np.asarray(o, dtype=float), actual, T, y_c)
    out[2] = o[2] + T * (correction.gyro_scale * actual[1] + correction.gyro_bias)
    return out
