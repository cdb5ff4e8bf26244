"""Heading θ from a yaw-rate gyro: bias estimated over a still period, then integrated by stamps (ROS-free)."""
from __future__ import annotations

from gpmpc_ros.io.messages import MessageError


class HeadingIntegrator:
    """θ(t) = initial_heading + ∫ (rate − bias) dt, unwrapped.

    Each sample's rate is held over the interval that ends at its stamp (a gyro reports the mean
    rate since its previous sample), which is exact for the simulated robot's piecewise-constant
    yaw rate. Until `bias_duration_s` of samples has been seen the robot must stand still; the mean
    rate over that period is the bias and no heading is available yet.
    """

    def __init__(self, *, initial_heading: float = 0.0, bias_duration_s: float = 0.0) -> None:
        """Args: initial_heading [rad]: θ at the first sample; bias_duration_s [s]: still period, 0 = no bias."""
        if bias_duration_s < 0.0:
            raise ValueError(f'bias_duration_s must be >= 0, got {bias_duration_s}')
        self.initial_heading = float(initial_heading)
        self.bias_duration_s = float(bias_duration_s)
        self.bias = 0.0  # [rad/s]
        self._start: float | None = None
        self._last: float | None = None
        self._rate_sum = 0.0
        self._count = 0
        self._heading = self.initial_heading
        self.calibrated = self.bias_duration_s == 0.0

    @property
    def heading(self) -> float | None:
        """θ [rad], or None while the bias is still being estimated."""
        return self._heading if self.calibrated else None

    def update(self, t: float, rate: float) -> float | None:
        """Add the sample `rate` [rad/s] stamped `t` [s]; return the heading (None while calibrating).

        Raises:
            MessageError: `t` is not after the previous stamp (duplicate or out of order).
        """
        if self._last is not None and t <= self._last:
            raise MessageError(f'stamp {t:.9f} s is not after the previous one {self._last:.9f} s')
        previous, self._last = self._last, t
        if self._start is None:
            self._start = t
        if not self.calibrated:
            self._rate_sum += rate
            self._count += 1
            if t - self._start >= self.bias_duration_s:
                self.bias = self._rate_sum / self._count
                self.calibrated = True
            return None
        if previous is not None:
            self._heading += (rate - self.bias) * (t - previous)
        return self._heading

    def reset(self) -> None:
        """Heading back to `initial_heading`; the bias estimate is kept."""
        self._heading = self.initial_heading
