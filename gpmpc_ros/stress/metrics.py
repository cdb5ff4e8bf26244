"""ROS-free figures of the stress runs: stop latencies, memory growth, bounded series.

Inputs are plain arrays of times [s] and values; outputs are dicts ready for JSON.
"""
from __future__ import annotations

import numpy as np

from gpmpc_ros.analysis.stats import percentiles

ZERO_EPS = 1e-12  # a Twist with |v|, |w| at most this is a stop
MIN_GROWTH_SAMPLES = 6  # after warm-up, for `memory_growth`: two windows of 3


def stop_latency(*, input_t: np.ndarray, cut_t: float, cmd_t: np.ndarray, cmd: np.ndarray) -> dict:
    """Time from the last input before a cut to the first zero command after it.

    Args:
        input_t: times [s] the input was sent (header stamps), sorted.
        cut_t: time [s] the input was cut.
        cmd_t: receive times [s] of the velocity commands, sorted; cmd: (n, 2) [v, w].
    Returns: last_input_t, stop_t, latency_s (None if no stop), moving (the last command before the
        cut was non-zero, i.e. the stop is the cut's and not the goal's).
    """
    before = input_t[input_t <= cut_t]
    last = float(before[-1]) if before.size else float('nan')
    stopped = np.all(np.abs(cmd) <= ZERO_EPS, axis=1)
    after = np.flatnonzero((cmd_t > last) & stopped)
    prior = np.flatnonzero(cmd_t <= last)
    moving = bool(prior.size and not stopped[prior[-1]])
    stop = float(cmd_t[after[0]]) if after.size else None
    return {'last_input_t': last, 'stop_t': stop, 'latency_s': None if stop is None else stop - last,
            'moving': moving}


def resumed(*, cmd_t: np.ndarray, cmd: np.ndarray, start_t: float, end_t: float) -> bool:
    """Whether a non-zero command was received in [start_t, end_t] [s]."""
    window = (cmd_t >= start_t) & (cmd_t <= end_t)
    return bool(np.any(np.abs(cmd[window]) > ZERO_EPS))


def latency_stats(latencies_s: list[float]) -> dict:
    """n, p50, p95 and max of latencies [s] (keys n, p50_s, p95_s, max_s; None without latencies)."""
    return {key if key == 'n' else f'{key}_s': value
            for key, value in percentiles(latencies_s, quantiles=(50, 95)).items()}


def settle_time(*, t: np.ndarray, speed: np.ndarray, start_t: float, threshold: float) -> float | None:
    """First time [s] after start_t from which |speed| stays below threshold to the end; None if never."""
    window = t > start_t
    above = np.flatnonzero(window & (np.abs(speed) >= threshold))
    inside = np.flatnonzero(window)
    if inside.size == 0 or (above.size and above[-1] == inside[-1]):
        return None
    return float(t[above[-1] + 1]) if above.size else float(t[inside[0]])


def memory_growth(*, t: np.ndarray, rss_mb: np.ndarray, warmup_t: float, window_frac: float = 0.1) -> dict:
    """RSS growth after warm-up: median of the last window minus median of the first window after warm-up.

    Args:
        t: sample times [s]; rss_mb: RSS [MB] at those times.
        warmup_t: samples before this time [s] are warm-up and ignored.
        window_frac: each window is this fraction of the post-warm-up samples (at least 3 samples).
    Returns: growth_mb, slope_mb_per_h (least squares after warm-up), start_mb, end_mb (all None with
        fewer than MIN_GROWTH_SAMPLES after warm-up), n.
    """
    keep = t >= warmup_t
    tt, rr = t[keep], rss_mb[keep]
    if tt.size < MIN_GROWTH_SAMPLES:
        return {'growth_mb': None, 'slope_mb_per_h': None, 'start_mb': None, 'end_mb': None, 'n': int(tt.size)}
    w = max(3, int(window_frac * tt.size))
    start, end = float(np.median(rr[:w])), float(np.median(rr[-w:]))
    slope = float(np.polyfit(tt, rr, 1)[0]) * 3600.0
    return {'growth_mb': end - start, 'slope_mb_per_h': slope, 'start_mb': start, 'end_mb': end,
            'n': int(tt.size)}


def bounded(values: np.ndarray) -> dict:
    """Whether a size series stopped growing: the maximum of its second half is no more than of its first."""
    v = np.asarray(values, float)
    if v.size < 2:
        return {'bounded': None, 'max_first_half': None, 'max_second_half': None}
    half = v.size // 2
    first, second = float(v[:half].max()), float(v[half:].max())
    return {'bounded': second <= first, 'max_first_half': first, 'max_second_half': second}
