"""Heading θ from a yaw-rate gyro: bias estimated over a still period, then integrated by stamps (ROS-free)."""
from __future__ import annotations

import math

from gpmpc_ros.io.messages import CLOCK_JUMP_NS, NS_PER_S, MessageError

#: Largest plausible yaw rate [rad/s]: 2000 °/s, the widest range of common MEMS gyros.
MAX_RATE = 35.0
#: Largest plausible |mean| and spread (std) of a still robot's gyro samples [rad/s]: five times a
#: Kobuki gyro's ~0.01 rad/s bias; a turn at the experiment's 0.2 rad/s limit is four times more.
MAX_STILL_RATE = 0.05


class StillPeriodError(MessageError):
    """The samples of a still period show motion: no bias taken, the still period starts again."""


class HeadingIntegrator:
    """θ(t) = initial_heading + ∫ (rate − bias) dt, unwrapped.

    Each sample's rate is held over the interval that ends at its stamp (a gyro reports the mean
    rate since its previous sample), which is exact for the simulated robot's piecewise-constant
    yaw rate. Until `bias_duration_s` of samples has been seen the robot must stand still; the mean
    rate over that period is the bias and no heading is available yet. A period whose mean or spread
    exceeds `max_still_rate` (the robot turned, or was bumped) is refused and starts again: its mean
    would have been a bias the size of the motion, a standing robot's heading drifting by it for
    good. A rate beyond `max_rate` is
    rejected; a stamp more than `CLOCK_JUMP_NS` from the previous one (a restarted clock or a bogus
    stamp) restarts the integration there, so one bad stamp neither adds a long interval nor blocks
    every later sample.
    """

    def __init__(self, *, initial_heading: float = 0.0, bias_duration_s: float = 0.0,
                 max_rate: float = MAX_RATE, max_still_rate: float = MAX_STILL_RATE) -> None:
        """Args:
            initial_heading: [rad] θ at the first sample.
            bias_duration_s: [s] the still period; 0 = no bias.
            max_rate: [rad/s] larger |rate| samples are rejected.
            max_still_rate: [rad/s] the largest |mean| and spread of a still period's samples.
        """
        if bias_duration_s < 0.0:
            raise ValueError(f'bias_duration_s must be >= 0, got {bias_duration_s}')
        for name, value in (('max_rate', max_rate), ('max_still_rate', max_still_rate)):
            if not value > 0.0:
                raise ValueError(f'{name} must be > 0, got {value}')
        self.initial_heading = float(initial_heading)
        self.bias_duration_s = float(bias_duration_s)
        self.max_rate = float(max_rate)
        self.max_still_rate = float(max_still_rate)
        self.bias = 0.0  # [rad/s]
        self._start: float | None = None
        self._last: float | None = None
        self._rate_sum = 0.0
        self._square_sum = 0.0
        self._count = 0
        self._heading = self.initial_heading
        self.calibrated = self.bias_duration_s == 0.0

    def update(self, t: float, rate: float) -> float | None:
        """Add the sample `rate` [rad/s] stamped `t` [s]; return the heading (None while calibrating).

        Raises:
            MessageError: `rate` is not finite or beyond `max_rate`; `t` is not after the previous
                stamp (duplicate or out of order); `t` jumped (then the integration restarts at `t`).
            StillPeriodError: the still period `t` ends shows motion (it starts again at `t`).
        """
        if not math.isfinite(rate) or abs(rate) > self.max_rate:
            raise MessageError(f'yaw rate {rate} rad/s is beyond ±{self.max_rate} rad/s')
        if self._last is not None and abs(t - self._last) > CLOCK_JUMP_NS / NS_PER_S:
            jump, self._last = t - self._last, t
            if not self.calibrated:
                self._restart_still_period(t)
            raise MessageError(f'stamp jumped by {jump:.3f} s: integration restarts at {t:.9f} s')
        if self._last is not None and t <= self._last:
            raise MessageError(f'stamp {t:.9f} s is not after the previous one {self._last:.9f} s')
        previous, self._last = self._last, t
        if self._start is None:
            self._start = t
        if not self.calibrated:
            self._rate_sum += rate
            self._square_sum += rate * rate
            self._count += 1
            if t - self._start >= self.bias_duration_s:
                mean = self._rate_sum / self._count
                spread = math.sqrt(max(self._square_sum / self._count - mean * mean, 0.0))
                if abs(mean) > self.max_still_rate or spread > self.max_still_rate:
                    self._restart_still_period(t)
                    raise StillPeriodError(
                        f'still period refused: its samples have mean {mean:.4f} rad/s and spread {spread:.4f} '
                        f'rad/s, beyond the {self.max_still_rate:g} rad/s of a still robot (it moved): keep it '
                        f'still; the {self.bias_duration_s:g} s still period starts again at {t:.9f} s')
                self.bias = mean
                self.calibrated = True
            return None
        if previous is not None:
            self._heading += (rate - self.bias) * (t - previous)
        return self._heading

    def _restart_still_period(self, t: float) -> None:
        self._start, self._rate_sum, self._square_sum, self._count = t, 0.0, 0.0, 0

    def reset(self) -> None:
        """Heading back to `initial_heading`; the bias estimate is kept."""
        self._heading = self.initial_heading
